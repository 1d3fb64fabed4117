//! The synchronous learning loop a worker wraps: rollouts, PPO on r̂, the candidate pool, reward refits.

use super::evaluative::{self, CreditWindow, FeedbackCounts};
use super::hmodel::{HConfig, HFitReport, HModel, HSample};
use super::ppo::{ActBatch, Ppo, PpoConfig, RolloutBuffer, UpdateStats};
use super::query::{select_pairs, QuerySelection};
use super::reward::{FitReport, RewardConfig, RewardEnsemble};
use super::rollout::{self, Evaluation, RewardSource, Rollouts, Shaping};
use super::schedule::LabelSchedule;
use super::segment::{Preference, Segment};
use super::teacher::Teacher;
use crate::config::{BetaSchedule, Combination, CreditShape, SilenceModel};
use crate::sim::{self, Action, ActionSpace, Env};
use anyhow::{Context, Result};
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;
use std::sync::Arc;

/// Minibatch steps of behaviour cloning that start PPO from Ĥ's policy when presses come
/// first ([`Learner::distil_h`]).
pub const DISTIL_STEPS: usize = 500;

/// Everything that defines a learning run.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct LearnerConfig {
    pub env_id: String,
    pub seed: u64,
    pub ppo: PpoConfig,
    pub reward: RewardConfig,
    /// Steps per segment (cartpole: 50 steps = 1 s at 50 fps).
    pub segment_len: usize,
    /// Most recent segments kept as query candidates.
    pub pool_size: usize,
    pub query: QuerySelection,
    /// Evaluative feedback (Ĥ and how it is combined with the policy); `None`: pairs only.
    #[serde(default)]
    pub evaluative: Option<EvaluativeLearning>,
}

/// How a learner uses evaluative feedback.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct EvaluativeLearning {
    pub combination: Combination,
    pub beta: BetaSchedule,
    pub credit_from_s: f32,
    pub credit_to_s: f32,
    pub credit_shape: CreditShape,
    pub silence: SilenceModel,
    /// PPO's base reward when no reward model exists: the environment's own (TAMER+RL on a
    /// built-in task's MDP reward) instead of nothing but β·Ĥ.
    pub use_env_reward: bool,
    pub h: HConfig,
    /// Policy shaping's state grid, in standard deviations per cell.
    pub shaping_cell: f32,
}

impl EvaluativeLearning {
    /// `env_id`'s defaults (credit shape, Ĥ) with the rule and β given.
    pub fn new(env_id: &str, combination: Combination, beta: BetaSchedule) -> Self {
        let defaults = super::defaults::env_defaults(env_id);
        EvaluativeLearning {
            combination,
            beta,
            credit_from_s: 4.0,
            credit_to_s: 0.2,
            credit_shape: defaults.credit_shape,
            silence: SilenceModel::Ignore,
            use_env_reward: false,
            h: defaults.h,
            shaping_cell: 0.5,
        }
    }

    pub fn window(&self) -> CreditWindow {
        CreditWindow {
            from_s: self.credit_from_s,
            to_s: self.credit_to_s,
            shape: self.credit_shape,
        }
    }
}

impl LearnerConfig {
    pub fn for_env(id: &str, seed: u64) -> LearnerConfig {
        let defaults = super::defaults::env_defaults(id);
        LearnerConfig {
            env_id: id.to_string(),
            seed,
            ppo: defaults.learned_ppo,
            reward: RewardConfig {
                use_actions: defaults.reward_uses_actions,
                ..RewardConfig::default()
            },
            segment_len: defaults.segment_len,
            pool_size: 400,
            query: QuerySelection::default(),
            evaluative: None,
        }
    }
}

/// What one training iteration did.
#[derive(Clone, Debug, serde::Serialize)]
pub struct IterationReport {
    pub env_steps: usize,
    pub policy_version: i64,
    /// PPO updated the policy (false while no reward model exists).
    pub updated: bool,
    pub stats: Option<UpdateStats>,
    /// Mean true return of fixed-horizon episodes that ended in this iteration.
    pub mean_true_episode_return: Option<f32>,
    /// r̂'s value of an episode of this iteration's batch (see `Collected`).
    pub mean_predicted_episode_return: Option<f32>,
    pub new_segments: usize,
    /// Mean |r̂| (or |true reward| / 0) per step PPO trained on: the preferences' share.
    pub reward_part_preferences: f32,
    /// Mean |β·Ĥ| per step: the presses' share; with Q augmentation the mean |β·(Ĥ − mean
    /// Ĥ)| added to PPO's normalised advantages; `None` when Ĥ does not enter PPO's update.
    pub reward_part_evaluative: Option<f32>,
    pub beta: Option<f32>,
}

/// A resumable snapshot of a learner (the candidate pool and optimiser moments are not kept).
#[derive(Clone, Debug)]
pub struct Checkpoint {
    pub policy: Vec<u8>,
    pub reward: Option<Vec<u8>>,
    pub env_steps: usize,
    pub policy_version: i64,
    pub reward_version: i64,
    pub h: Option<Vec<u8>>,
    pub h_version: i64,
}

/// Policy, reward model and candidate pool of one experiment.
pub struct Learner {
    cfg: LearnerConfig,
    obs_dim: usize,
    action_space: ActionSpace,
    ppo: Ppo,
    rollouts: Rollouts,
    ensemble: Option<RewardEnsemble>,
    pool: VecDeque<Arc<Segment>>,
    env_steps: usize,
    policy_version: i64,
    reward_version: i64,
    rng: ChaCha8Rng,
    h: Option<HModel>,
    counts: FeedbackCounts,
    h_version: i64,
    /// The environment watch clips are played in, and the seeds of its episodes.
    watch_env: Box<dyn Env>,
    watch_seeds: ChaCha8Rng,
    /// The watched episode's current observation and step (clips continue it).
    watch_obs: Option<(Vec<f32>, usize)>,
    act_rng: ChaCha8Rng,
}

/// Actions for `obs` (`[n * obs_dim]`) by a combination rule of PPO's policy, Ĥ and the
/// feedback counts; greedy picks the most likely. Log-probabilities and values are PPO's own,
/// so PPO learns from the actions taken (as TAMER+RL's agent learns from executed actions).
#[allow(clippy::too_many_arguments)]
fn act_combined(
    ppo: &mut Ppo,
    h: Option<&HModel>,
    counts: &FeedbackCounts,
    rule: Combination,
    beta: f32,
    obs: &[f32],
    greedy: bool,
    rng: &mut ChaCha8Rng,
) -> Result<ActBatch> {
    let space = ppo.action_space().clone();
    let outputs = ppo.actor_outputs(obs)?;
    let values = ppo.values(obs)?;
    let n = outputs.len();
    let mut actions = Vec::with_capacity(n);
    match &space {
        ActionSpace::Discrete(k) => {
            let h_all = match h {
                Some(h) => h.predict_all(obs)?,
                None => vec![vec![0.0; *k]; n],
            };
            for (i, (logits, hs)) in outputs.iter().zip(&h_all).enumerate() {
                let deltas = match rule {
                    Combination::PolicyShaping { .. } => {
                        let d = ppo.obs_dim();
                        counts.deltas(&obs[i * d..(i + 1) * d], *k)
                    }
                    _ => vec![0.0; *k],
                };
                // Without Ĥ there is no opinion to act on: TAMER acts uniformly at random,
                // control sharing by the policy alone (not by argmax of zeros, action 0).
                let probs = match (rule, h) {
                    (Combination::Tamer { .. }, None) => vec![1.0 / *k as f32; *k],
                    (Combination::ControlSharing, None) => evaluative::softmax(logits),
                    _ => evaluative::combined_distribution(rule, beta, logits, hs, &deltas),
                };
                let a = if greedy {
                    evaluative::argmax(&probs)
                } else {
                    evaluative::sample_index(&probs, rng)
                };
                actions.push(Action::Discrete(a));
            }
        }
        ActionSpace::Continuous { low, high } => {
            let sampled = ppo.act(obs)?;
            let d = ppo.obs_dim();
            for (i, (mean, own)) in outputs.iter().zip(sampled.actions).enumerate() {
                let own = if greedy {
                    Action::Continuous(mean.clone())
                } else {
                    own
                };
                let take_h = match rule {
                    Combination::Tamer { .. } => true,
                    Combination::ControlSharing => {
                        rng.gen::<f32>() < evaluative::control_sharing_probability(beta)
                    }
                    _ => false,
                };
                let chosen = match (take_h, h) {
                    (true, Some(h)) => {
                        // argmax over candidates: the policy's action and uniform ones in the box.
                        let mut cands = vec![own.to_stored()];
                        for _ in 0..31 {
                            cands.push(
                                low.iter()
                                    .zip(high)
                                    .map(|(l, u)| rng.gen_range(*l..=*u))
                                    .collect(),
                            );
                        }
                        let rows: Vec<f32> = (0..cands.len())
                            .flat_map(|_| obs[i * d..(i + 1) * d].iter().copied())
                            .collect();
                        let scores = h.predict(&rows, &cands)?;
                        Action::Continuous(cands.swap_remove(evaluative::argmax(&scores)))
                    }
                    _ => own,
                };
                actions.push(chosen);
            }
        }
    }
    let mut log_probs = Vec::with_capacity(n);
    for (out, a) in outputs.iter().zip(&actions) {
        log_probs.push(ppo.log_prob_of(out, &a.to_stored())?);
    }
    Ok(ActBatch {
        actions,
        log_probs,
        values,
    })
}

/// Q augmentation's advantage term for every transition of `buffer`: β·(Ĥ(s, a) − a state
/// baseline), the baseline being the mean of Ĥ over the actions (discrete) or Ĥ of the
/// policy's mean action (continuous).
fn q_augmentation_bonus(
    ppo: &Ppo,
    h: &HModel,
    beta: f32,
    buffer: &RolloutBuffer,
) -> Result<Vec<f32>> {
    let taken = buffer.stored_actions();
    match ppo.action_space() {
        ActionSpace::Discrete(_) => Ok(h
            .predict_all(&buffer.obs)?
            .iter()
            .zip(&taken)
            .map(|(hs, a)| {
                let a = a.first().map_or(0, |x| x.max(0.0) as usize);
                evaluative::augmented_advantage(hs, a, beta)
            })
            .collect()),
        space => {
            let applied: Vec<Vec<f32>> = taken.iter().map(|a| space.clip_stored(a)).collect();
            let means: Vec<Vec<f32>> = ppo
                .actor_outputs(&buffer.obs)?
                .iter()
                .map(|m| space.clip_stored(m))
                .collect();
            let h_taken = h.predict(&buffer.obs, &applied)?;
            let h_mean = h.predict(&buffer.obs, &means)?;
            Ok(h_taken
                .iter()
                .zip(&h_mean)
                .map(|(t, m)| beta * (t - m))
                .collect())
        }
    }
}

impl Learner {
    pub fn new(cfg: LearnerConfig) -> Result<Self> {
        let env = sim::try_make(&cfg.env_id)?;
        let (obs_dim, action_space) = (env.observation_dim(), env.action_space());
        let ppo = Ppo::new(obs_dim, action_space.clone(), cfg.ppo.clone(), cfg.seed)?;
        let rollouts = Rollouts::new(
            &cfg.env_id,
            cfg.ppo.num_envs,
            cfg.segment_len,
            cfg.seed.wrapping_add(1),
        )?;
        let rng = ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(2));
        if let Some(ev) = &cfg.evaluative {
            let discrete = matches!(action_space, ActionSpace::Discrete(_));
            ev.combination
                .check_fits(&cfg.env_id, discrete)
                .map_err(anyhow::Error::msg)?;
        }
        Ok(Learner {
            h: None,
            counts: FeedbackCounts::default(),
            h_version: 0,
            watch_env: sim::try_make(&cfg.env_id)?,
            watch_seeds: ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(5)),
            watch_obs: None,
            act_rng: ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(6)),
            obs_dim,
            action_space,
            ppo,
            rollouts,
            ensemble: None,
            pool: VecDeque::new(),
            env_steps: 0,
            policy_version: 0,
            reward_version: 0,
            rng,
            cfg,
        })
    }

    pub fn config(&self) -> &LearnerConfig {
        &self.cfg
    }
    pub fn env_steps(&self) -> usize {
        self.env_steps
    }
    pub fn policy_version(&self) -> i64 {
        self.policy_version
    }
    pub fn reward_version(&self) -> i64 {
        self.reward_version
    }
    pub fn ppo(&self) -> &Ppo {
        &self.ppo
    }
    pub fn ensemble(&self) -> Option<&RewardEnsemble> {
        self.ensemble.as_ref()
    }
    /// Query candidates, oldest first.
    pub fn pool(&self) -> impl Iterator<Item = &Arc<Segment>> {
        self.pool.iter()
    }
    pub fn pool_len(&self) -> usize {
        self.pool.len()
    }

    /// Refits the reward model on `prefs` (creating it on first use) and bumps `reward_version`.
    pub fn fit_reward(&mut self, prefs: &[Preference]) -> Result<FitReport> {
        if self.ensemble.is_none() {
            let seed = self.cfg.seed.wrapping_add(3);
            self.ensemble = Some(RewardEnsemble::new(
                self.obs_dim,
                &self.action_space,
                self.cfg.reward.clone(),
                seed,
            )?);
        }
        let ensemble = self.ensemble.as_mut().context("reward model missing")?;
        let report = ensemble.fit(prefs)?;
        self.reward_version += 1;
        Ok(report)
    }

    pub fn h_model(&self) -> Option<&HModel> {
        self.h.as_ref()
    }
    pub fn h_version(&self) -> i64 {
        self.h_version
    }

    /// β of the combination rule now (its schedule at the current env step); `None` without
    /// evaluative feedback.
    pub fn beta(&self) -> Option<f32> {
        self.cfg
            .evaluative
            .as_ref()
            .map(|ev| ev.beta.beta(self.env_steps as u64))
    }

    /// PPO trains (every rule but TAMER alone, which acts on Ĥ only).
    pub fn uses_ppo(&self) -> bool {
        !matches!(
            self.cfg.evaluative.as_ref().map(|e| e.combination),
            Some(Combination::Tamer { .. })
        )
    }

    /// Refits Ĥ on credited presses (creating it on first use) and bumps `h_version`; with
    /// policy shaping, the feedback counts are rebuilt from the same samples.
    pub fn fit_h(&mut self, samples: &[HSample]) -> Result<HFitReport> {
        let ev = self
            .cfg
            .evaluative
            .clone()
            .context("this learner takes no evaluative feedback")?;
        if self.h.is_none() {
            self.h = Some(HModel::new(
                self.obs_dim,
                &self.action_space,
                ev.h.clone(),
                self.cfg.seed.wrapping_add(7),
            )?);
        }
        let h = self.h.as_mut().context("Ĥ missing")?;
        let report = h.fit(samples)?;
        self.count_feedback(samples);
        self.h_version += 1;
        Ok(report)
    }

    /// With policy shaping, rebuilds its feedback counts Δ from credited samples: at every
    /// Ĥ fit, and after a restart, once the stored presses are credited again (the counts
    /// are not stored with Ĥ, and without them the rule would act as the bare policy).
    pub fn count_feedback(&mut self, samples: &[HSample]) {
        if let Some(ev) = &self.cfg.evaluative {
            if let Combination::PolicyShaping { .. } = ev.combination {
                self.counts = FeedbackCounts::from_samples(samples, ev.shaping_cell);
            }
        }
    }

    /// Plays one watch clip: the next `steps` steps of the acting policy (the combination
    /// rule, sampling) in an episode of the namesake task that goes on from clip to clip, as
    /// if the agent played continuously; a new episode starts when one ends. A learner that
    /// trains no policy (TAMER alone) acts only in these clips, so their steps are its
    /// environment steps; PPO's budget counts only its own rollouts.
    pub fn watch_clip(&mut self, steps: usize) -> Result<Segment> {
        let acts_only_when_watched = !self.uses_ppo();
        let seg = self.play_watch_clip(steps)?;
        if acts_only_when_watched {
            self.env_steps += seg.len();
        }
        Ok(seg)
    }

    fn play_watch_clip(&mut self, steps: usize) -> Result<Segment> {
        let (mut obs, mut episode_steps) = match self.watch_obs.take() {
            Some(state) => state,
            None => (self.watch_env.reset(self.watch_seeds.next_u64()), 0),
        };
        let mut seg = Segment {
            env_seed: 0,
            start_step: episode_steps,
            policy_version: self.policy_version,
            observations: Vec::with_capacity(steps),
            actions: Vec::with_capacity(steps),
            true_rewards: Vec::with_capacity(steps),
            render_states: Vec::with_capacity(steps),
        };
        let space = self.action_space.clone();
        for _ in 0..steps {
            let action = self.choose(&obs, false)?;
            seg.render_states
                .push(self.watch_env.render_state_acting(&action));
            let tr = self.watch_env.step(&action);
            seg.actions.push(space.clip_stored(&action.to_stored()));
            seg.observations.push(std::mem::replace(&mut obs, tr.obs));
            seg.true_rewards.push(tr.reward);
            episode_steps += 1;
            if tr.terminated || episode_steps >= self.watch_env.max_episode_steps() {
                obs = self.watch_env.reset(self.watch_seeds.next_u64());
                episode_steps = 0;
            }
        }
        self.watch_obs = Some((obs, episode_steps));
        Ok(seg)
    }

    /// Like [`Learner::watch_clip`], acting by `rule` instead of the configured combination
    /// (e.g. TAMER on Ĥ while presses come first in an experiment of both kinds).
    pub fn watch_clip_acting(&mut self, steps: usize, rule: Combination) -> Result<Segment> {
        let saved = self
            .cfg
            .evaluative
            .as_mut()
            .map(|ev| std::mem::replace(&mut ev.combination, rule));
        let seg = self.play_watch_clip(steps);
        if let (Some(old), Some(ev)) = (saved, self.cfg.evaluative.as_mut()) {
            ev.combination = old;
        }
        seg
    }

    /// Starts PPO's policy from Ĥ's: behaviour cloning of argmaxₐ Ĥ(s, a) in the states of
    /// `observations` (`[n * obs_dim]`, e.g. the watched ones) for `steps` minibatches
    /// ([`DISTIL_STEPS`] are enough). Discrete actions only; `None` without Ĥ or states.
    /// Returns the fraction of those states where PPO's most likely action is then Ĥ's.
    pub fn distil_h(&mut self, observations: &[f32], steps: usize) -> Result<Option<f32>> {
        let (Some(h), ActionSpace::Discrete(_)) = (&self.h, &self.action_space) else {
            return Ok(None);
        };
        if observations.is_empty() {
            return Ok(None);
        }
        let best: Vec<usize> = h
            .predict_all(observations)?
            .iter()
            .map(|hs| evaluative::argmax(hs))
            .collect();
        let stored: Vec<Vec<f32>> = best
            .iter()
            .map(|a| Action::Discrete(*a).to_stored())
            .collect();
        let minibatch = self.cfg.ppo.minibatch_size();
        self.ppo.imitate(observations, &stored, steps, minibatch)?;
        let agreeing = self
            .ppo
            .actor_outputs(observations)?
            .iter()
            .zip(&best)
            .filter(|(logits, a)| evaluative::argmax(logits) == **a)
            .count();
        Ok(Some(agreeing as f32 / best.len() as f32))
    }

    /// The acting policy's action in one state: PPO's alone, or the combination rule's.
    pub fn choose(&mut self, obs: &[f32], greedy: bool) -> Result<Action> {
        let Some(ev) = self.cfg.evaluative.clone() else {
            return if greedy {
                self.ppo.greedy_action(obs)
            } else {
                Ok(self.ppo.act(obs)?.actions.remove(0))
            };
        };
        let beta = ev.beta.beta(self.env_steps as u64);
        let mut batch = act_combined(
            &mut self.ppo,
            self.h.as_ref(),
            &self.counts,
            ev.combination,
            beta,
            obs,
            greedy,
            &mut self.act_rng,
        )?;
        let action = batch.actions.remove(0);
        Ok(match (&self.action_space, action) {
            (ActionSpace::Continuous { .. }, Action::Continuous(a)) => {
                Action::Continuous(self.action_space.clip_stored(&a))
            }
            (_, a) => a,
        })
    }

    /// One PPO iteration: a rollout on r̂ (plus β·Ĥ with evaluative feedback) then an
    /// update. Before any reward signal exists the untrained policy only collects segments
    /// (so the first labels come from it). TAMER alone never trains PPO.
    pub fn train_iteration(&mut self) -> Result<IterationReport> {
        self.iteration(true)
    }

    /// Rolls out the current policy for candidate segments only: no update, and its steps
    /// do not count against PPO's budget. A learner restored from a checkpoint has an empty
    /// pool, and while PPO waits for labels nothing else would fill it. Returns the
    /// segments added.
    pub fn refill_pool(&mut self) -> Result<usize> {
        Ok(self.iteration(false)?.new_segments)
    }

    fn iteration(&mut self, update: bool) -> Result<IterationReport> {
        let ev = self.cfg.evaluative.clone();
        let beta = ev.as_ref().map(|e| e.beta.beta(self.env_steps as u64));
        let shaping = match (&self.h, beta) {
            (Some(h), Some(beta)) if self.uses_ppo() => Some(Shaping { h, beta }),
            _ => None,
        };
        // Reward shaping and Q augmentation teach PPO from Ĥ itself; the other rules use Ĥ
        // only to choose actions (REFERENCE §2), so PPO learns from its own reward alone.
        let teaches_ppo = matches!(
            ev.as_ref().map(|e| e.combination),
            Some(Combination::RewardShaping | Combination::QAugmentation)
        );
        let source = match (&self.ensemble, &ev) {
            (Some(ensemble), _) => Some(RewardSource::Learned(ensemble)),
            (None, Some(e)) if e.use_env_reward => Some(RewardSource::True),
            (None, Some(_)) if shaping.is_some() && teaches_ppo => Some(RewardSource::Zero),
            _ => None,
        };
        let train = update && source.is_some() && self.uses_ppo();
        let (counts, h_ref, act_rng) = (&self.counts, self.h.as_ref(), &mut self.act_rng);
        let mut act = ev.as_ref().map(|e| {
            let rule = e.combination;
            let beta = beta.unwrap_or(0.0);
            move |ppo: &mut Ppo, obs: &[f32]| {
                act_combined(ppo, h_ref, counts, rule, beta, obs, false, act_rng)
            }
        });
        let act_fn = act.as_mut().map(|f| f as &mut super::rollout::ActFn);
        let augments = matches!(
            ev.as_ref().map(|e| e.combination),
            Some(Combination::QAugmentation)
        );
        let (reward_shaping, augmentation) = match (train && teaches_ppo, augments) {
            (false, _) => (None, None),
            (true, false) => (shaping, None),
            (true, true) => (None, shaping),
        };
        let mut collected = self.rollouts.collect_with(
            &mut self.ppo,
            source.unwrap_or(RewardSource::True),
            self.policy_version,
            act_fn,
            reward_shaping,
        )?;
        if let Some(Shaping { h, beta }) = augmentation {
            let bonus = q_augmentation_bonus(&self.ppo, h, beta, &collected.buffer)?;
            let n = bonus.len().max(1) as f32;
            collected.reward_part_shaping = Some(bonus.iter().map(|b| b.abs()).sum::<f32>() / n);
            collected.buffer.advantage_bonus = bonus;
        }
        let stats = if train {
            let progress = self.env_steps as f32 / self.cfg.ppo.total_timesteps.max(1) as f32;
            Some(self.ppo.update(&collected.buffer, progress)?)
        } else {
            None
        };
        if update {
            self.env_steps += collected.env_steps;
        }
        let updated = stats.is_some();
        if updated {
            self.policy_version += 1;
        }
        let new_segments = collected.segments.len();
        for s in collected.segments {
            if self.pool.len() >= self.cfg.pool_size.max(1) {
                self.pool.pop_front();
            }
            self.pool.push_back(Arc::new(s));
        }
        Ok(IterationReport {
            env_steps: self.env_steps,
            policy_version: self.policy_version,
            updated,
            stats,
            mean_true_episode_return: collected.mean_true_episode_return,
            mean_predicted_episode_return: collected.mean_predicted_episode_return,
            new_segments,
            reward_part_preferences: collected.reward_part_base,
            reward_part_evaluative: collected.reward_part_shaping,
            beta,
        })
    }

    /// Up to `n` pairs from the pool for labelling, chosen by `cfg.query`.
    pub fn propose_pairs(&mut self, n: usize) -> Result<Vec<(Arc<Segment>, Arc<Segment>)>> {
        let pool = self.pool.make_contiguous();
        let pairs = select_pairs(
            pool,
            n,
            &self.cfg.query,
            self.ensemble.as_ref(),
            &mut self.rng,
        )?;
        Ok(pairs
            .into_iter()
            .map(|(a, b)| (pool[a].clone(), pool[b].clone()))
            .collect())
    }

    /// Greedy episodes of the namesake task, acting as the combination rule does.
    pub fn evaluate(&self, episodes: usize, seed: u64) -> Result<Evaluation> {
        let Some(ev) = self.cfg.evaluative.clone() else {
            return rollout::evaluate(&self.cfg.env_id, &self.ppo, episodes, seed);
        };
        // Evaluation must not disturb the learner: a copy of the policy acts, with its own rng.
        let mut ppo = Ppo::from_bytes(
            self.obs_dim,
            self.action_space.clone(),
            self.cfg.ppo.clone(),
            seed,
            &self.ppo.to_bytes()?,
        )?;
        let beta = ev.beta.beta(self.env_steps as u64);
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xE7A1);
        let space = self.action_space.clone();
        rollout::evaluate_with(&self.cfg.env_id, episodes, seed, |obs| {
            let mut batch = act_combined(
                &mut ppo,
                self.h.as_ref(),
                &self.counts,
                ev.combination,
                beta,
                obs,
                true,
                &mut rng,
            )?;
            Ok(match batch.actions.remove(0) {
                Action::Continuous(a) => Action::Continuous(space.clip_stored(&a)),
                a => a,
            })
        })
    }

    pub fn checkpoint(&self) -> Result<Checkpoint> {
        Ok(Checkpoint {
            policy: self.ppo.to_bytes()?,
            reward: self.ensemble.as_ref().map(|e| e.to_bytes()).transpose()?,
            env_steps: self.env_steps,
            policy_version: self.policy_version,
            reward_version: self.reward_version,
            h: self.h.as_ref().map(|h| h.to_bytes()).transpose()?,
            h_version: self.h_version,
        })
    }

    /// A learner resumed from `checkpoint` (fresh rollouts, empty pool, zeroed Adam moments).
    pub fn restore(cfg: LearnerConfig, checkpoint: &Checkpoint) -> Result<Self> {
        let mut learner = Learner::new(cfg)?;
        learner.ppo = Ppo::from_bytes(
            learner.obs_dim,
            learner.action_space.clone(),
            learner.cfg.ppo.clone(),
            learner
                .cfg
                .seed
                .wrapping_add(checkpoint.policy_version as u64),
            &checkpoint.policy,
        )?;
        if let Some(bytes) = &checkpoint.reward {
            learner.ensemble = Some(RewardEnsemble::from_bytes(
                learner.obs_dim,
                &learner.action_space,
                learner.cfg.reward.clone(),
                bytes,
            )?);
        }
        if let (Some(bytes), Some(ev)) = (&checkpoint.h, &learner.cfg.evaluative) {
            learner.h = Some(HModel::from_bytes(
                learner.obs_dim,
                &learner.action_space,
                ev.h.clone(),
                bytes,
            )?);
        }
        learner.env_steps = checkpoint.env_steps;
        learner.policy_version = checkpoint.policy_version;
        learner.reward_version = checkpoint.reward_version;
        learner.h_version = checkpoint.h_version;
        Ok(learner)
    }

    /// Takes a stored reward model and Ĥ (weights and version), each if given, in place of
    /// its own: a restarted worker resumes with the newest ones, fitted on durable labels,
    /// whichever checkpoint its policy comes from. Ĥ is ignored without evaluative feedback.
    pub fn adopt_models(
        &mut self,
        reward: Option<(Vec<u8>, i64)>,
        h: Option<(Vec<u8>, i64)>,
    ) -> Result<()> {
        if let Some((bytes, version)) = reward {
            self.ensemble = Some(RewardEnsemble::from_bytes(
                self.obs_dim,
                &self.action_space,
                self.cfg.reward.clone(),
                &bytes,
            )?);
            self.reward_version = version;
        }
        if let (Some((bytes, version)), Some(ev)) = (h, &self.cfg.evaluative) {
            self.h = Some(HModel::from_bytes(
                self.obs_dim,
                &self.action_space,
                ev.h.clone(),
                &bytes,
            )?);
            self.h_version = version;
        }
        Ok(())
    }
}

/// How a simulated-teacher run went.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SimulatedRun {
    pub evaluation: Evaluation,
    /// Queries answered (including "can't tell").
    pub labels: usize,
    pub refits: usize,
    pub env_steps: usize,
    pub last_fit: Option<FitReport>,
    pub wall_seconds: f64,
}

/// Runs the whole loop in memory with a simulated teacher answering instantly: labels arrive
/// per [`LabelSchedule`] (a quarter from the random policy), the reward model is refit after
/// every `refit_every` new labels, PPO trains for `cfg.ppo.total_timesteps`; then `eval_episodes`
/// greedy episodes are scored.
pub fn simulate(
    cfg: LearnerConfig,
    teacher: &Teacher,
    total_labels: usize,
    refit_every: usize,
    eval_episodes: usize,
) -> Result<SimulatedRun> {
    let schedule = LabelSchedule::new(Some(total_labels), cfg.ppo.total_timesteps);
    simulate_with(
        cfg,
        teacher,
        schedule,
        refit_every,
        eval_episodes,
        |_, _| {},
    )
}

/// [`simulate`], calling `on_iteration` after every training iteration (for progress logs).
pub fn simulate_with(
    cfg: LearnerConfig,
    teacher: &Teacher,
    schedule: LabelSchedule,
    refit_every: usize,
    eval_episodes: usize,
    mut on_iteration: impl FnMut(&Learner, &IterationReport),
) -> Result<SimulatedRun> {
    let started = std::time::Instant::now();
    let total_timesteps = cfg.ppo.total_timesteps;
    let total_labels = schedule.total_labels.unwrap_or(usize::MAX);
    let mut teacher_rng = ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(4));
    let seed = cfg.seed;
    let verbose = std::env::var_os("CLICKER_LEARN_VERBOSE").is_some();
    let mut learner = Learner::new(cfg)?;
    let mut prefs: Vec<Preference> = Vec::new();
    let (mut asked, mut refits, mut last_fit) = (0usize, 0usize, None);
    // Enough random-policy segments that the first batch has distinct pairs to choose from.
    let initial = schedule.labels_wanted(0);
    while learner.pool_len() < (2 * initial).max(8) {
        learner.train_iteration()?;
    }
    loop {
        let wanted = if learner.ensemble().is_none() {
            initial
        } else {
            schedule.labels_wanted(learner.env_steps())
        };
        let due = wanted.saturating_sub(asked);
        if due > 0 && (learner.ensemble().is_none() || due >= refit_every || wanted >= total_labels)
        {
            for (left, right) in learner.propose_pairs(due)? {
                asked += 1;
                let choice =
                    teacher.choose(&left.true_rewards, &right.true_rewards, &mut teacher_rng);
                if let Some(mu_left) = choice.mu_left() {
                    prefs.push(Preference {
                        left,
                        right,
                        mu_left,
                        noise: None,
                    });
                }
            }
            if !prefs.is_empty() {
                let fit_started = std::time::Instant::now();
                let fit = learner.fit_reward(&prefs)?;
                if verbose {
                    let pool: Vec<&Arc<Segment>> = learner.pool().collect();
                    let pairs: Vec<(&Segment, &Segment)> = (0..pool.len().saturating_sub(7))
                        .map(|i| (pool[i].as_ref(), pool[i + 7].as_ref()))
                        .collect();
                    let acc = learner
                        .ensemble()
                        .map(|e| e.accuracy_against_truth(&pairs))
                        .transpose()?;
                    let equal = prefs.iter().filter(|p| p.mu_left == 0.5).count();
                    eprintln!(
                        "  pool accuracy {acc:?}, equal labels {equal}/{}",
                        prefs.len()
                    );
                    if let Some(e) = learner.ensemble() {
                        let (mut on, mut off, mut n_on, mut n_off) = (0.0, 0.0, 0, 0);
                        let mut lo_on = f32::INFINITY;
                        let mut hi_off = f32::NEG_INFINITY;
                        let mut hi_state = Vec::new();
                        for seg in &pool {
                            for ((r, t), o) in e
                                .predict_segment(seg)?
                                .into_iter()
                                .zip(&seg.true_rewards)
                                .zip(&seg.observations)
                            {
                                if *t > 0.5 {
                                    on += r;
                                    n_on += 1;
                                    lo_on = lo_on.min(r);
                                } else {
                                    off += r;
                                    n_off += 1;
                                    if r > hi_off {
                                        hi_off = r;
                                        hi_state = o.clone();
                                    }
                                }
                            }
                        }
                        eprintln!("  best outside state {hi_state:?}");
                        eprintln!("  pool steps: r̂ in region {:.2} (n {n_on}, min {lo_on:.2}), outside {:.2} (n {n_off}, max {hi_off:.2})", on / n_on.max(1) as f32, off / n_off.max(1) as f32);
                    }
                    eprintln!(
                        "fit at {} steps, {} labels, {:.2}s: {fit:?}",
                        learner.env_steps(),
                        asked,
                        fit_started.elapsed().as_secs_f64()
                    );
                }
                last_fit = Some(fit);
                refits += 1;
            }
        }
        if learner.env_steps() >= total_timesteps {
            break;
        }
        let report = learner.train_iteration()?;
        on_iteration(&learner, &report);
    }
    let evaluation = learner.evaluate(eval_episodes, seed.wrapping_add(1000))?;
    Ok(SimulatedRun {
        evaluation,
        labels: asked,
        refits,
        env_steps: learner.env_steps(),
        last_fit,
        wall_seconds: started.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A learner on `env_id` combining Ĥ by Q augmentation with β = 1.
    fn q_augmenting_learner(env_id: &str) -> Learner {
        let mut cfg = LearnerConfig::for_env(env_id, 0);
        cfg.evaluative = Some(EvaluativeLearning::new(
            env_id,
            Combination::QAugmentation,
            BetaSchedule::Constant { initial: 1.0 },
        ));
        Learner::new(cfg).unwrap()
    }

    #[test]
    fn control_sharing_before_any_press_acts_by_the_policy_not_by_action_0() {
        // β = 1 would always take argmax Ĥ; with no Ĥ yet there is nothing to take, and a
        // fresh policy on cartpole pushes both ways.
        let mut ppo = Ppo::new(
            4,
            ActionSpace::Discrete(2),
            LearnerConfig::for_env("cartpole", 0).ppo,
            0,
        )
        .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let obs: Vec<f32> = (0..4 * 200)
            .map(|_| rng.gen_range(-0.05f32..0.05))
            .collect();
        let batch = act_combined(
            &mut ppo,
            None,
            &FeedbackCounts::default(),
            Combination::ControlSharing,
            1.0,
            &obs,
            false,
            &mut rng,
        )
        .unwrap();
        let right = batch
            .actions
            .iter()
            .filter(|a| matches!(a, Action::Discrete(1)))
            .count();
        assert!((60..=140).contains(&right), "{right} of 200 pushed right");
    }

    /// 200 presses near CartPole's upright state: "push left" (action 0) good, "push
    /// right" bad, alternately.
    fn left_is_good_on_cartpole(seed: u64) -> Vec<HSample> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..200)
            .map(|i| HSample {
                obs: (0..4).map(|_| rng.gen_range(-0.2f32..0.2)).collect(),
                action: vec![(i % 2) as f32],
                target: if i % 2 == 0 { 1.0 } else { -1.0 },
                weight: 1.0,
                press: Some(i as u64),
            })
            .collect()
    }

    #[test]
    fn q_augmentation_teaches_ppo_the_action_h_favours_without_touching_its_reward() {
        // Ĥ says "push left" (action 0) is good and "push right" bad in every state; no pairs,
        // so PPO's reward is zero and only Q augmentation's advantage term can teach it.
        let mut learner = q_augmenting_learner("cartpole");
        let samples = left_is_good_on_cartpole(1);
        learner.fit_h(&samples).unwrap();
        let left_share = |learner: &Learner| {
            let obs: Vec<f32> = samples.iter().flat_map(|s| s.obs.clone()).collect();
            let picks = learner.ppo().actor_outputs(&obs).unwrap();
            picks.iter().filter(|l| l[0] > l[1]).count() as f32 / picks.len() as f32
        };
        let before = left_share(&learner);
        let mut report = None;
        for _ in 0..10 {
            report = Some(learner.train_iteration().unwrap());
        }
        let report = report.unwrap();
        let after = left_share(&learner);
        assert!(
            after > 0.95 && after > before,
            "left before {before}, after {after}"
        );
        assert_eq!(report.reward_part_preferences, 0.0);
        let part = report
            .reward_part_evaluative
            .expect("Ĥ entered PPO's update");
        assert!(part > 0.1, "mean |β·(Ĥ − mean Ĥ)| {part}");
    }

    /// Each frame of a watched clip draws the action its segment pairs with it (mountaincar's
    /// exhaust is the throttle of `actions[k]`), not the previous one.
    #[test]
    fn a_watched_frame_draws_the_action_taken_in_it() {
        let mut learner = Learner::new(LearnerConfig::for_env("mountaincar", 0)).unwrap();
        let clip = learner.watch_clip(40).unwrap();
        assert_eq!(clip.actions.len(), clip.render_states.len());
        for (k, (action, state)) in clip.actions.iter().zip(&clip.render_states).enumerate() {
            assert_eq!(
                state[1],
                action[0] - 1.0,
                "frame {k}: throttle {} for action {}",
                state[1],
                action[0]
            );
        }
    }

    #[test]
    fn the_rules_that_only_choose_actions_keep_h_out_of_ppos_reward() {
        // Ĥ fitted as above; with action biasing, control sharing or policy shaping it may
        // steer the agent's actions but never enters the reward PPO learns from: with no
        // pairs and no task reward there is nothing to learn from, so PPO makes no update.
        let samples = left_is_good_on_cartpole(3);
        for rule in [
            Combination::ActionBiasing,
            Combination::ControlSharing,
            Combination::PolicyShaping { consistency: 0.8 },
        ] {
            let mut cfg = LearnerConfig::for_env("cartpole", 0);
            cfg.evaluative = Some(EvaluativeLearning::new(
                "cartpole",
                rule,
                BetaSchedule::Constant { initial: 1.0 },
            ));
            let mut learner = Learner::new(cfg).unwrap();
            learner.fit_h(&samples).unwrap();
            let report = learner.train_iteration().unwrap();
            assert!(!report.updated, "{rule:?}: PPO updated on Ĥ");
            assert_eq!(report.reward_part_evaluative, None, "{rule:?}");
        }
        // Reward shaping, by contrast, trains PPO on β·Ĥ.
        let mut cfg = LearnerConfig::for_env("cartpole", 0);
        cfg.evaluative = Some(EvaluativeLearning::new(
            "cartpole",
            Combination::RewardShaping,
            BetaSchedule::Constant { initial: 1.0 },
        ));
        let mut shaping = Learner::new(cfg).unwrap();
        shaping.fit_h(&samples).unwrap();
        let report = shaping.train_iteration().unwrap();
        assert!(report.updated);
        assert!(report.reward_part_evaluative.is_some_and(|p| p > 0.1));
    }

    #[test]
    fn q_augmentation_on_continuous_actions_measures_h_against_the_policys_mean_action() {
        // Ĥ rewards positive torque on pendulum; the term is Ĥ(s, a) − Ĥ(s, mean action).
        let mut learner = q_augmenting_learner("pendulum");
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let samples: Vec<HSample> = (0..200)
            .map(|i| {
                let torque = rng.gen_range(-2.0f32..2.0);
                HSample {
                    obs: (0..3).map(|_| rng.gen_range(-1.0f32..1.0)).collect(),
                    action: vec![torque],
                    target: if torque > 0.0 { 1.0 } else { -1.0 },
                    weight: 1.0,
                    press: Some(i as u64),
                }
            })
            .collect();
        learner.fit_h(&samples).unwrap();
        let report = learner.train_iteration().unwrap();
        assert!(report.updated);
        let part = report
            .reward_part_evaluative
            .expect("Ĥ entered PPO's update");
        assert!(part.is_finite() && part > 0.0, "mean |term| {part}");
    }

    #[test]
    fn ppo_on_the_true_reward_improves_cartpole() {
        let cfg = PpoConfig {
            total_timesteps: 150_000,
            ..PpoConfig::for_env("cartpole")
        };
        let untrained = Ppo::new(4, ActionSpace::Discrete(2), cfg.clone(), 0).unwrap();
        let before = rollout::evaluate("cartpole", &untrained, 10, 7)
            .unwrap()
            .mean_return;
        let ppo = rollout::train_on_true_reward("cartpole", cfg, 0)
            .unwrap()
            .ppo;
        let after = rollout::evaluate("cartpole", &ppo, 10, 7)
            .unwrap()
            .mean_return;
        eprintln!("true-reward PPO: {before} → {after}");
        assert!(
            after >= 150.0 && after > before + 100.0,
            "{before} → {after}"
        );
    }

    /// Continuous control: a diagonal-Gaussian policy with normalised observations and
    /// rewards learns to reach. The untrained policy's greedy, near-zero torques leave the tip
    /// where it starts (−13.8 on these episodes); 60k steps measured −6.3.
    #[test]
    fn ppo_on_the_true_reward_improves_reacher() {
        let cfg = PpoConfig {
            total_timesteps: 60_000,
            ..PpoConfig::for_env("reacher")
        };
        let env = crate::sim::make("reacher").unwrap();
        let untrained =
            Ppo::new(env.observation_dim(), env.action_space(), cfg.clone(), 3).unwrap();
        let before = rollout::evaluate("reacher", &untrained, 10, 7)
            .unwrap()
            .mean_return;
        let run = rollout::train_on_true_reward("reacher", cfg, 3).unwrap();
        let after = rollout::evaluate("reacher", &run.ppo, 10, 7)
            .unwrap()
            .mean_return;
        eprintln!("true-reward PPO on reacher: {before} → {after}");
        assert!(after >= -15.0 && after > before + 5.0, "{before} → {after}");
        // The normalisation statistics travel with the weights.
        let bytes = run.ppo.to_bytes().unwrap();
        let restored = Ppo::from_bytes(
            env.observation_dim(),
            env.action_space(),
            run.ppo.config().clone(),
            3,
            &bytes,
        )
        .unwrap();
        let obs = [0.3, 0.9, 0.2, -0.1, 0.05, 0.1, 1.0, -2.0, 0.02, -0.04];
        assert_eq!(
            run.ppo.greedy_action(&obs).unwrap(),
            restored.greedy_action(&obs).unwrap()
        );
    }

    #[test]
    fn a_checkpoint_restores_the_same_policy_and_reward() {
        let mut learner = Learner::new(LearnerConfig::for_env("cartpole", 5)).unwrap();
        learner.train_iteration().unwrap();
        let pairs = learner.propose_pairs(6).unwrap();
        let prefs: Vec<Preference> = pairs
            .into_iter()
            .map(|(left, right)| Preference {
                mu_left: 0.5,
                left,
                right,
                noise: None,
            })
            .collect();
        learner.fit_reward(&prefs).unwrap();
        let report = learner.train_iteration().unwrap();
        assert!(report.updated && learner.policy_version() == 1 && learner.reward_version() == 1);
        let ck = learner.checkpoint().unwrap();
        let restored = Learner::restore(learner.config().clone(), &ck).unwrap();
        let obs = [0.01, 0.0, -0.02, 0.1];
        assert_eq!(
            restored.ppo().greedy_action(&obs).unwrap(),
            learner.ppo().greedy_action(&obs).unwrap()
        );
        let seg = &prefs[0].left;
        assert_eq!(
            restored.ensemble().unwrap().predict_segment(seg).unwrap(),
            learner.ensemble().unwrap().predict_segment(seg).unwrap()
        );
        assert_eq!(restored.env_steps(), learner.env_steps());
        // Restored, it has no candidates to pair; a refill rolls some out without training
        // on them or spending PPO's budget.
        let mut restored = restored;
        assert_eq!(restored.pool_len(), 0);
        let added = restored.refill_pool().unwrap();
        assert!(added > 0 && restored.pool_len() == added, "{added}");
        assert_eq!(restored.env_steps(), learner.env_steps());
        assert_eq!(restored.policy_version(), learner.policy_version());
        assert_eq!(
            restored.ppo().greedy_action(&obs).unwrap(),
            learner.ppo().greedy_action(&obs).unwrap(),
            "not trained"
        );
    }

    /// The product benchmark: `cargo test --release --lib -- --ignored oracle_benchmark --nocapture`.
    #[test]
    #[ignore]
    fn oracle_benchmark_reaches_475_from_100_labels() {
        let labels: usize = std::env::var("CLICKER_BENCH_LABELS")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(100);
        let mut all_ok = true;
        for seed in 0..3 {
            let run = simulate(
                LearnerConfig::for_env("cartpole", seed),
                &Teacher::Oracle,
                labels,
                10,
                20,
            )
            .unwrap();
            eprintln!(
                "seed {seed}: mean return {:.1}, wall {:.1} s, labels {}, refits {}, env steps {}, last fit {:?}",
                run.evaluation.mean_return, run.wall_seconds, run.labels, run.refits, run.env_steps, run.last_fit
            );
            all_ok &= run.evaluation.mean_return >= 475.0 && run.wall_seconds <= 120.0;
        }
        assert!(all_ok);
    }
}

#[cfg(test)]
mod tuning {
    use super::*;

    fn env_usize(name: &str, default: usize) -> usize {
        std::env::var(name)
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(default)
    }

    /// Learning curve of PPO on the true reward: `cargo test --release --lib -- --ignored true_reward_curve --nocapture`.
    /// One oracle run with knobs: `ENV=cartpole SEED=0 STEPS=100000 LABELS=100 cargo test --release --lib -- --ignored oracle_run --nocapture`.
    #[test]
    #[ignore]
    fn oracle_run() {
        let env_id = std::env::var("ENV").unwrap_or_else(|_| "cartpole".into());
        let mut cfg = LearnerConfig::for_env(&env_id, env_usize("SEED", 0) as u64);
        cfg.ppo.total_timesteps = env_usize("STEPS", cfg.ppo.total_timesteps);
        if let Some(lr) = std::env::var("LR").ok().and_then(|s| s.parse().ok()) {
            cfg.ppo.learning_rate = lr;
        }
        cfg.reward.min_steps = env_usize("RMIN", cfg.reward.min_steps);
        cfg.reward.max_steps = env_usize("RMAX", cfg.reward.max_steps);
        cfg.reward.batch_pairs = env_usize("RBATCH", cfg.reward.batch_pairs);
        if let Some(lr) = std::env::var("RLR").ok().and_then(|s| s.parse().ok()) {
            cfg.reward.learning_rate = lr;
        }
        if let Some(v) = std::env::var("ENT").ok().and_then(|s| s.parse().ok()) {
            cfg.ppo.ent_coef = v;
        }
        if std::env::var_os("TANH").is_some() {
            cfg.reward.output_tanh = true;
        }
        if let Some(v) = std::env::var("CLIP").ok().and_then(|s| s.parse().ok()) {
            cfg.reward.input_clip = v;
        }
        if std::env::var_os("NOACT").is_some() {
            cfg.reward.use_actions = false;
        }
        if std::env::var_os("UNIFORM").is_some() {
            cfg.query = QuerySelection::Uniform;
        }
        let started = std::time::Instant::now();
        let mut it = 0;
        let mut schedule =
            LabelSchedule::new(Some(env_usize("LABELS", 100)), cfg.ppo.total_timesteps);
        if let Some(tau) = std::env::var("TAU").ok().and_then(|s| s.parse().ok()) {
            schedule.timescale = tau;
        }
        let run = simulate_with(
            cfg,
            &Teacher::Oracle,
            schedule,
            env_usize("REFIT", 10),
            20,
            |l, r| {
                it += 1;
                if it % env_usize("EVERY", 10) == 0 {
                    let e = l.evaluate(5, 7).unwrap().mean_return;
                    let ent = r.stats.as_ref().map(|s| s.entropy).unwrap_or(f32::NAN);
                    eprintln!(
                        "{} steps {:.1}s eval {e:.0} train {:?} entropy {ent:.3}",
                        r.env_steps,
                        started.elapsed().as_secs_f64(),
                        r.mean_true_episode_return
                    );
                }
            },
        )
        .unwrap();
        eprintln!(
            "RESULT mean {:.1} wall {:.1}s labels {} refits {} steps {}",
            run.evaluation.mean_return, run.wall_seconds, run.labels, run.refits, run.env_steps
        );
    }

    #[test]
    #[ignore]
    fn true_reward_curve() {
        let lr: f64 = std::env::var("LR")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(1e-3);
        let cfg = PpoConfig {
            total_timesteps: env_usize("STEPS", 150_000),
            learning_rate: lr,
            num_envs: env_usize("ENVS", 4),
            num_steps: env_usize("NSTEPS", 128),
            ..PpoConfig::for_env("cartpole")
        };
        let started = std::time::Instant::now();
        let mut ppo = Ppo::new(
            4,
            ActionSpace::Discrete(2),
            cfg.clone(),
            env_usize("SEED", 0) as u64,
        )
        .unwrap();
        let mut rollouts = Rollouts::new("cartpole", cfg.num_envs, 50, 1).unwrap();
        let (mut steps, mut it) = (0, 0);
        while steps < cfg.total_timesteps {
            let c = rollouts.collect(&mut ppo, RewardSource::True, 0).unwrap();
            steps += c.env_steps;
            ppo.update(&c.buffer, steps as f32 / cfg.total_timesteps as f32)
                .unwrap();
            it += 1;
            if it % env_usize("EVERY", 10) == 0 {
                let e = rollout::evaluate("cartpole", &ppo, 5, 7)
                    .unwrap()
                    .mean_return;
                eprintln!(
                    "{steps} steps {:.1}s eval {e:.0} train {:?}",
                    started.elapsed().as_secs_f64(),
                    c.mean_true_episode_return
                );
            }
        }
    }
}
