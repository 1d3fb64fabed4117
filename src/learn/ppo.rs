//! PPO (clipped surrogate) after CleanRL's `ppo.py`: config, rollout buffer, GAE, and the update.

use super::nets::{self, Activation, Mlp, ACTOR_HEAD_GAIN, CRITIC_HEAD_GAIN, HIDDEN_GAIN};
use super::settings::{lay_settings, Settings};
use crate::sim::{Action, ActionSpace};
use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// PPO hyperparameters, named as CleanRL's `ppo.py` and with its defaults.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct PpoConfig {
    /// Adam learning rate (annealed linearly to 0 when `anneal_lr`).
    pub learning_rate: f64,
    /// Parallel environments per rollout.
    pub num_envs: usize,
    /// Steps per environment per rollout.
    pub num_steps: usize,
    /// Anneal the learning rate linearly over training.
    pub anneal_lr: bool,
    /// Discount factor.
    pub gamma: f32,
    /// GAE λ.
    pub gae_lambda: f32,
    /// Minibatches per epoch.
    pub num_minibatches: usize,
    /// Epochs over each rollout.
    pub update_epochs: usize,
    /// Normalise advantages per minibatch.
    pub norm_adv: bool,
    /// Surrogate clipping coefficient.
    pub clip_coef: f32,
    /// Clip the value loss as the policy.
    pub clip_vloss: bool,
    /// Entropy bonus coefficient.
    pub ent_coef: f32,
    /// Value loss coefficient.
    pub vf_coef: f32,
    /// Global gradient-norm clipping threshold.
    pub max_grad_norm: f32,
    /// Stop the epochs early when the approximate KL exceeds this.
    pub target_kl: Option<f32>,
    /// Environment steps of the whole run (for annealing and the label schedule).
    pub total_timesteps: usize,
    /// Width of the actor's and critic's two hidden layers.
    pub hidden: usize,
    /// Initial log standard deviation of a Gaussian policy (continuous actions).
    pub init_log_std: f32,
    /// Normalise observations by running mean and variance, clipped to ±10 (CleanRL's
    /// continuous-action script wraps envs in `NormalizeObservation`).
    #[serde(default)]
    pub norm_obs: bool,
    /// Scale rewards by the running standard deviation of the discounted return, clipped to
    /// ±10 (gymnasium's `NormalizeReward`, as CleanRL's continuous-action script).
    #[serde(default)]
    pub norm_reward: bool,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            learning_rate: 2.5e-4,
            num_envs: 4,
            num_steps: 128,
            anneal_lr: true,
            gamma: 0.99,
            gae_lambda: 0.95,
            num_minibatches: 4,
            update_epochs: 4,
            norm_adv: true,
            clip_coef: 0.2,
            clip_vloss: true,
            ent_coef: 0.01,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            target_kl: None,
            total_timesteps: 500_000,
            hidden: 64,
            init_log_std: 0.0,
            norm_obs: false,
            norm_reward: false,
        }
    }
}

impl PpoConfig {
    /// The environment's default settings (see [`super::defaults::env_defaults`]).
    pub fn for_env(id: &str) -> PpoConfig {
        super::defaults::env_defaults(id).ppo
    }

    /// `num_envs · num_steps`.
    pub fn batch_size(&self) -> usize {
        self.num_envs * self.num_steps
    }

    /// `batch_size / num_minibatches`.
    pub fn minibatch_size(&self) -> usize {
        self.batch_size() / self.num_minibatches.max(1)
    }

    /// These settings with `settings` (CleanRL's names → JSON values) laid on, checked as
    /// [`PpoConfig::check`]; the message names an unknown setting or a wrong value.
    pub fn with_settings(&self, settings: &Settings) -> std::result::Result<PpoConfig, String> {
        let cfg = lay_settings(self, settings, "PPO")?;
        cfg.check()?;
        Ok(cfg)
    }

    /// Ranges PPO can train with (a zero batch or a minibatch larger than the rollout would
    /// fail deep inside an update); the message names the setting.
    pub fn check(&self) -> std::result::Result<(), String> {
        use super::settings::{check_count as count_in, check_range as finite_in};
        finite_in("learning_rate", self.learning_rate, 1e-7, 1.0)?;
        count_in("num_envs", self.num_envs, 1, 64)?;
        count_in("num_steps", self.num_steps, 1, 16_384)?;
        count_in(
            "num_minibatches",
            self.num_minibatches,
            1,
            self.batch_size(),
        )?;
        if !self
            .batch_size()
            .is_multiple_of(self.num_minibatches.max(1))
        {
            return Err(format!(
                "num_minibatches must divide the batch of num_envs × num_steps = {} steps \
                 (else the last minibatch is a remnant); got {}",
                self.batch_size(),
                self.num_minibatches
            ));
        }
        count_in("update_epochs", self.update_epochs, 1, 100)?;
        count_in("total_timesteps", self.total_timesteps, 1, 1_000_000_000)?;
        count_in("hidden", self.hidden, 1, 1024)?;
        finite_in("gamma", f64::from(self.gamma), 0.0, 1.0)?;
        finite_in("gae_lambda", f64::from(self.gae_lambda), 0.0, 1.0)?;
        finite_in("clip_coef", f64::from(self.clip_coef), 0.0, 10.0)?;
        finite_in("ent_coef", f64::from(self.ent_coef), 0.0, 10.0)?;
        finite_in("vf_coef", f64::from(self.vf_coef), 0.0, 100.0)?;
        finite_in("max_grad_norm", f64::from(self.max_grad_norm), 1e-6, 1e6)?;
        finite_in("init_log_std", f64::from(self.init_log_std), -10.0, 5.0)?;
        if let Some(kl) = self.target_kl {
            finite_in("target_kl", f64::from(kl), 1e-9, 100.0)?;
        }
        Ok(())
    }
}

/// One rollout of `num_steps × num_envs` transitions, as PPO consumes it.
#[derive(Clone, Debug)]
pub struct RolloutBuffer {
    pub num_steps: usize,
    pub num_envs: usize,
    pub obs_dim: usize,
    /// Width of a stored action (1 for discrete).
    pub act_dim: usize,
    pub obs: Vec<f32>,          // [num_steps, num_envs, obs_dim]
    pub actions: Vec<f32>,      // [num_steps, num_envs, act_dim] stored actions
    pub logprobs: Vec<f32>,     // [num_steps, num_envs]
    pub rewards: Vec<f32>,      // [num_steps, num_envs] reward used for training
    pub values: Vec<f32>,       // [num_steps, num_envs]
    pub terminated: Vec<bool>, // [num_steps, num_envs] episode failed after this step: no bootstrap
    pub truncated: Vec<bool>,  // [num_steps, num_envs] episode hit the time limit after this step
    pub final_values: Vec<f32>, // [num_steps, num_envs] V(last obs of the episode) where truncated
    pub next_values: Vec<f32>, // [num_envs] V(obs after the last step)
    /// `[num_steps, num_envs]` added to each advantage after normalisation (Q augmentation's
    /// β·(Ĥ(s, a) − baseline)); zeros otherwise.
    pub advantage_bonus: Vec<f32>,
}

impl RolloutBuffer {
    pub fn new(num_steps: usize, num_envs: usize, obs_dim: usize, act_dim: usize) -> Self {
        let n = num_steps * num_envs;
        RolloutBuffer {
            num_steps,
            num_envs,
            obs_dim,
            act_dim,
            obs: vec![0.0; n * obs_dim],
            actions: vec![0.0; n * act_dim],
            logprobs: vec![0.0; n],
            rewards: vec![0.0; n],
            values: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            final_values: vec![0.0; n],
            next_values: vec![0.0; num_envs],
            advantage_bonus: vec![0.0; n],
        }
    }

    /// The stored actions, one vector per transition, `[num_steps * num_envs]`.
    pub fn stored_actions(&self) -> Vec<Vec<f32>> {
        self.actions
            .chunks_exact(self.act_dim.max(1))
            .map(|c| c.to_vec())
            .collect()
    }
}

/// Generalised advantage estimation over `[num_steps, num_envs]` arrays.
///
/// An episode that `terminated` after step t contributes no bootstrap; one `truncated` by the
/// time limit bootstraps from `final_values[t]` (fixed-horizon rollouts end this way); the
/// last step bootstraps from `next_values`. Returns `(advantages, returns)`.
#[allow(clippy::too_many_arguments)]
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    terminated: &[bool],
    truncated: &[bool],
    final_values: &[f32],
    next_values: &[f32],
    num_envs: usize,
    gamma: f32,
    gae_lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let n = rewards.len();
    let num_steps = n / num_envs.max(1);
    let mut advantages = vec![0f32; n];
    for (e, &bootstrap) in next_values.iter().enumerate().take(num_envs) {
        let mut lastgaelam = 0.0;
        for t in (0..num_steps).rev() {
            let i = t * num_envs + e;
            let (next_value, carry) = if terminated[i] {
                (0.0, 0.0)
            } else if truncated[i] {
                (final_values[i], 0.0)
            } else if t + 1 == num_steps {
                (bootstrap, lastgaelam)
            } else {
                (values[i + num_envs], lastgaelam)
            };
            // At the rollout's end `lastgaelam` is still 0, so the carry vanishes there.
            let delta = rewards[i] + gamma * next_value - values[i];
            lastgaelam = delta + gamma * gae_lambda * carry;
            advantages[i] = lastgaelam;
        }
    }
    let returns = advantages.iter().zip(values).map(|(a, v)| a + v).collect();
    (advantages, returns)
}

/// What one update measured (means over minibatches of the last epoch for the losses).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct UpdateStats {
    pub policy_loss: f32,
    pub value_loss: f32,
    pub entropy: f32,
    pub approx_kl: f32,
    pub clipfrac: f32,
    pub learning_rate: f64,
}

/// Actions chosen for a batch of observations, with what PPO needs to learn from them.
#[derive(Clone, Debug)]
pub struct ActBatch {
    pub actions: Vec<Action>,
    pub log_probs: Vec<f32>,
    pub values: Vec<f32>,
}

/// How the actor's output becomes a distribution over actions.
enum PolicyHead {
    /// Logits of a categorical distribution.
    Categorical,
    /// Mean of a diagonal Gaussian with a state-independent learnt log-std (`[dim]`).
    Gaussian { dim: usize, log_std: Tensor },
}

const LN_2PI: f32 = 1.837_877_1;

/// A PPO agent: separate actor and critic MLPs, one Adam optimiser.
pub struct Ppo {
    cfg: PpoConfig,
    obs_dim: usize,
    action_space: ActionSpace,
    varmap: VarMap,
    actor: Mlp,
    critic: Mlp,
    head: PolicyHead,
    opt: AdamW,
    rng: ChaCha8Rng,
    /// Observation statistics, frozen during a rollout and updated after each update.
    obs_stats: RunningMeanStd,
    /// Statistics of the discounted return, for reward scaling.
    return_stats: RunningMeanStd,
    /// Each env's running discounted return, carried across rollouts.
    discounted_returns: Vec<f32>,
}

/// Running mean and variance (Chan et al.'s parallel update, as gymnasium's `RunningMeanStd`).
#[derive(Clone, Debug)]
struct RunningMeanStd {
    mean: Vec<f64>,
    var: Vec<f64>,
    count: f64,
}

impl RunningMeanStd {
    fn new(dim: usize) -> Self {
        RunningMeanStd {
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
            count: 1e-4,
        }
    }

    /// Folds in `rows` vectors of `self.mean.len()` values each.
    fn update(&mut self, data: &[f32]) {
        let dim = self.mean.len().max(1);
        let n = (data.len() / dim) as f64;
        if n == 0.0 {
            return;
        }
        for k in 0..self.mean.len() {
            let column = data.iter().skip(k).step_by(dim).map(|x| f64::from(*x));
            let batch_mean = column.clone().sum::<f64>() / n;
            let batch_var = column.map(|x| (x - batch_mean).powi(2)).sum::<f64>() / n;
            let delta = batch_mean - self.mean[k];
            let total = self.count + n;
            self.mean[k] += delta * n / total;
            let m2 =
                self.var[k] * self.count + batch_var * n + delta * delta * self.count * n / total;
            self.var[k] = m2 / total;
        }
        self.count += n;
        // Kept at the precision they are saved with, so a restored agent acts exactly alike.
        let round = |x: &mut f64| *x = f64::from(*x as f32);
        self.mean.iter_mut().for_each(round);
        self.var.iter_mut().for_each(round);
        round(&mut self.count);
    }

    fn to_tensors(&self, prefix: &str) -> Result<Vec<(String, Tensor)>> {
        let f = |v: &[f64]| v.iter().map(|x| *x as f32).collect::<Vec<f32>>();
        let dev = &Device::Cpu;
        Ok(vec![
            (format!("{prefix}.mean"), Tensor::new(f(&self.mean), dev)?),
            (format!("{prefix}.var"), Tensor::new(f(&self.var), dev)?),
            (
                format!("{prefix}.count"),
                Tensor::new(&[self.count as f32], dev)?,
            ),
        ])
    }

    /// Reads statistics saved by [`RunningMeanStd::to_tensors`]; absent ones (weights from
    /// before normalisation existed) leave the defaults.
    fn load(
        &mut self,
        prefix: &str,
        tensors: &std::collections::HashMap<String, Tensor>,
    ) -> Result<()> {
        let read = |name: &str| -> Result<Option<Vec<f64>>> {
            match tensors.get(&format!("{prefix}.{name}")) {
                Some(t) => Ok(Some(
                    t.to_vec1::<f32>()?.into_iter().map(f64::from).collect(),
                )),
                None => Ok(None),
            }
        };
        if let (Some(mean), Some(var), Some(count)) = (read("mean")?, read("var")?, read("count")?)
        {
            anyhow::ensure!(
                mean.len() == self.mean.len() && var.len() == self.var.len(),
                "saved {prefix} statistics have the wrong size"
            );
            self.mean = mean;
            self.var = var;
            self.count = count.first().copied().unwrap_or(1e-4);
        }
        Ok(())
    }
}

/// Clip of normalised observations and scaled rewards.
const NORM_CLIP: f32 = 10.0;

impl Ppo {
    pub fn new(
        obs_dim: usize,
        action_space: ActionSpace,
        cfg: PpoConfig,
        seed: u64,
    ) -> Result<Self> {
        super::pin_compute_threads();
        let cfg_num_envs = cfg.num_envs;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let varmap = VarMap::new();
        let h = cfg.hidden;
        let act_out = action_space.encoded_dim();
        let actor = Mlp::new(
            &varmap,
            "actor",
            &[obs_dim, h, h, act_out],
            Activation::Tanh,
            HIDDEN_GAIN,
            ACTOR_HEAD_GAIN,
            &mut rng,
        )?;
        let critic = Mlp::new(
            &varmap,
            "critic",
            &[obs_dim, h, h, 1],
            Activation::Tanh,
            HIDDEN_GAIN,
            CRITIC_HEAD_GAIN,
            &mut rng,
        )?;
        let head = match &action_space {
            ActionSpace::Discrete(_) => PolicyHead::Categorical,
            ActionSpace::Continuous { low, .. } => PolicyHead::Gaussian {
                dim: low.len(),
                log_std: nets::new_var(
                    &varmap,
                    "log_std",
                    vec![cfg.init_log_std; low.len()],
                    &[low.len()],
                )?,
            },
        };
        let opt = AdamW::new(
            nets::sorted_vars(&varmap)?,
            ParamsAdamW {
                lr: cfg.learning_rate,
                eps: 1e-5,
                weight_decay: 0.0,
                ..ParamsAdamW::default()
            },
        )?;
        Ok(Ppo {
            cfg,
            obs_dim,
            action_space,
            varmap,
            actor,
            critic,
            head,
            opt,
            rng,
            obs_stats: RunningMeanStd::new(obs_dim),
            return_stats: RunningMeanStd::new(1),
            discounted_returns: vec![0.0; cfg_num_envs],
        })
    }

    pub fn config(&self) -> &PpoConfig {
        &self.cfg
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn action_space(&self) -> &ActionSpace {
        &self.action_space
    }

    /// `[n, obs_dim]`, normalised when `norm_obs`.
    fn obs_tensor(&self, obs: &[f32]) -> Result<Tensor> {
        let n = obs.len() / self.obs_dim.max(1);
        if !self.cfg.norm_obs {
            return Ok(Tensor::from_slice(obs, (n, self.obs_dim), &Device::Cpu)?);
        }
        let stats = &self.obs_stats;
        let normalised: Vec<f32> = obs
            .iter()
            .enumerate()
            .map(|(i, x)| {
                let k = i % self.obs_dim.max(1);
                let z = (f64::from(*x) - stats.mean[k]) / (stats.var[k] + 1e-8).sqrt();
                (z as f32).clamp(-NORM_CLIP, NORM_CLIP)
            })
            .collect();
        Ok(Tensor::from_vec(
            normalised,
            (n, self.obs_dim),
            &Device::Cpu,
        )?)
    }

    /// The rewards PPO learns from: `buffer.rewards`, scaled by the running standard
    /// deviation of each env's discounted return when `norm_reward`.
    fn training_rewards(&mut self, buffer: &RolloutBuffer) -> Vec<f32> {
        if !self.cfg.norm_reward {
            return buffer.rewards.clone();
        }
        let num_envs = buffer.num_envs.max(1);
        if self.discounted_returns.len() != num_envs {
            self.discounted_returns = vec![0.0; num_envs];
        }
        let mut returns = Vec::with_capacity(buffer.rewards.len());
        for (i, r) in buffer.rewards.iter().enumerate() {
            let e = i % num_envs;
            let ret = self.discounted_returns[e] * self.cfg.gamma + r;
            returns.push(ret);
            self.discounted_returns[e] = if buffer.terminated[i] || buffer.truncated[i] {
                0.0
            } else {
                ret
            };
        }
        self.return_stats.update(&returns);
        let scale = 1.0 / (self.return_stats.var[0] + 1e-8).sqrt() as f32;
        buffer
            .rewards
            .iter()
            .map(|r| (r * scale).clamp(-NORM_CLIP, NORM_CLIP))
            .collect()
    }

    /// V(s) for `obs` = `[n * obs_dim]`.
    pub fn values(&self, obs: &[f32]) -> Result<Vec<f32>> {
        if obs.is_empty() {
            return Ok(Vec::new());
        }
        Ok(self
            .critic
            .predict(&self.obs_tensor(obs)?)?
            .flatten_all()?
            .to_vec1::<f32>()?)
    }

    /// Samples an action for each of the `n` observations in `obs` = `[n * obs_dim]`.
    pub fn act(&mut self, obs: &[f32]) -> Result<ActBatch> {
        let x = self.obs_tensor(obs)?;
        let out = self.actor.predict(&x)?.to_vec2::<f32>()?; // [n, act_out]
        let values = self.critic.predict(&x)?.flatten_all()?.to_vec1::<f32>()?;
        let mut actions = Vec::with_capacity(out.len());
        let mut log_probs = Vec::with_capacity(out.len());
        match &self.head {
            PolicyHead::Categorical => {
                for logits in &out {
                    let max = logits.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                    let z: f32 = logits.iter().map(|l| (l - max).exp()).sum();
                    let u: f32 = self.rng.gen();
                    let mut acc = 0.0;
                    let mut chosen = logits.len() - 1;
                    for (i, l) in logits.iter().enumerate() {
                        acc += (l - max).exp() / z;
                        if u < acc {
                            chosen = i;
                            break;
                        }
                    }
                    log_probs.push(logits[chosen] - max - z.ln());
                    actions.push(Action::Discrete(chosen));
                }
            }
            PolicyHead::Gaussian { log_std, .. } => {
                let log_std = log_std.to_vec1::<f32>()?;
                for mean in &out {
                    let mut a = Vec::with_capacity(mean.len());
                    let mut lp = 0.0;
                    for (m, ls) in mean.iter().zip(&log_std) {
                        let eps: f32 = self.rng.sample(StandardNormal);
                        a.push(m + ls.exp() * eps);
                        lp += -0.5 * eps * eps - ls - 0.5 * LN_2PI;
                    }
                    log_probs.push(lp);
                    // The env clips to the box; the buffer keeps the unclipped sample (as CleanRL).
                    actions.push(Action::Continuous(a));
                }
            }
        }
        Ok(ActBatch {
            actions,
            log_probs,
            values,
        })
    }

    /// The actor's raw outputs for `obs` = `[n * obs_dim]`: logits (discrete) or Gaussian means.
    pub fn actor_outputs(&self, obs: &[f32]) -> Result<Vec<Vec<f32>>> {
        if obs.is_empty() {
            return Ok(Vec::new());
        }
        Ok(self
            .actor
            .predict(&self.obs_tensor(obs)?)?
            .to_vec2::<f32>()?)
    }

    /// log π(action) under the distribution whose actor outputs are `outputs` (one row of
    /// [`Ppo::actor_outputs`]); `action` stored as [`Action::to_stored`].
    pub fn log_prob_of(&self, outputs: &[f32], action: &[f32]) -> Result<f32> {
        match &self.head {
            PolicyHead::Categorical => {
                let i = action.first().copied().unwrap_or(0.0) as usize;
                let max = outputs.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let z: f32 = outputs.iter().map(|l| (l - max).exp()).sum();
                let l = outputs.get(i).context("action index out of range")?;
                Ok(l - max - z.ln())
            }
            PolicyHead::Gaussian { log_std, .. } => {
                let log_std = log_std.to_vec1::<f32>()?;
                Ok(outputs
                    .iter()
                    .zip(action)
                    .zip(&log_std)
                    .map(|((m, a), ls)| {
                        let z = (a - m) / ls.exp();
                        -0.5 * z * z - ls - 0.5 * LN_2PI
                    })
                    .sum())
            }
        }
    }

    /// The most likely action (mode) for one observation, clipped to the space.
    pub fn greedy_action(&self, obs: &[f32]) -> Result<Action> {
        let out = self
            .actor
            .predict(&self.obs_tensor(obs)?)?
            .to_vec2::<f32>()?;
        let row = out.into_iter().next().context("no observation given")?;
        Ok(match &self.action_space {
            ActionSpace::Discrete(_) => {
                let best = row
                    .iter()
                    .enumerate()
                    .fold(
                        (0, f32::NEG_INFINITY),
                        |b, (i, &l)| if l > b.1 { (i, l) } else { b },
                    )
                    .0;
                Action::Discrete(best)
            }
            ActionSpace::Continuous { low, high } => Action::Continuous(
                row.iter()
                    .zip(low.iter().zip(high))
                    .map(|(m, (lo, hi))| m.clamp(*lo, *hi))
                    .collect(),
            ),
        })
    }

    /// `(new log-probs [B], entropy [B])` of `actions` (`[B, act_dim]` stored) under the actor.
    fn log_prob_entropy(&self, obs: &Tensor, actions: &[f32]) -> Result<(Tensor, Tensor)> {
        let out = self.actor.forward(obs)?;
        let b = out.dim(0)?;
        match &self.head {
            PolicyHead::Categorical => {
                let logp_all = log_softmax_rows(&out)?;
                let idx: Vec<u32> = actions.iter().map(|a| *a as u32).collect();
                let idx = Tensor::from_vec(idx, (b, 1), &Device::Cpu)?;
                let logp = logp_all.gather(&idx, 1)?.squeeze(1)?;
                let entropy = (logp_all.exp()? * &logp_all)?.sum(1)?.neg()?;
                Ok((logp, entropy))
            }
            PolicyHead::Gaussian { dim, log_std } => {
                let a = Tensor::from_slice(actions, (b, *dim), &Device::Cpu)?;
                let ls = log_std.unsqueeze(0)?.broadcast_as((b, *dim))?;
                let z = ((a - &out)? / ls.exp()?)?;
                let logp = ((z.sqr()? * -0.5)? - &ls)?
                    .affine(1.0, -0.5 * LN_2PI as f64)?
                    .sum(1)?;
                let entropy = ls.affine(1.0, 0.5 + 0.5 * LN_2PI as f64)?.sum(1)?;
                Ok((logp, entropy))
            }
        }
    }

    /// One PPO update on `buffer`; `progress` in 0..1 is the fraction of training done (for
    /// learning-rate annealing).
    pub fn update(&mut self, buffer: &RolloutBuffer, progress: f32) -> Result<UpdateStats> {
        let cfg = self.cfg.clone();
        let lr = if cfg.anneal_lr {
            cfg.learning_rate * (1.0 - progress.clamp(0.0, 1.0) as f64).max(0.0)
        } else {
            cfg.learning_rate
        };
        self.opt.set_learning_rate(lr);
        let rewards = self.training_rewards(buffer);
        let (b_advantages, b_returns) = gae(
            &rewards,
            &buffer.values,
            &buffer.terminated,
            &buffer.truncated,
            &buffer.final_values,
            &buffer.next_values,
            buffer.num_envs,
            cfg.gamma,
            cfg.gae_lambda,
        );
        let batch_size = buffer.num_steps * buffer.num_envs;
        let minibatch_size = (batch_size / cfg.num_minibatches.max(1)).max(1);
        let (obs_dim, act_dim) = (buffer.obs_dim, buffer.act_dim);
        let vars = nets::sorted_vars(&self.varmap)?;
        let mut b_inds: Vec<usize> = (0..batch_size).collect();
        let mut stats = UpdateStats {
            learning_rate: lr,
            ..UpdateStats::default()
        };
        'epochs: for epoch in 0..cfg.update_epochs {
            b_inds.shuffle(&mut self.rng);
            let (mut pl, mut vl, mut ent, mut kl, mut cf, mut count) =
                (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
            for mb_inds in b_inds.chunks(minibatch_size) {
                let m = mb_inds.len();
                let mut mb_obs = Vec::with_capacity(m * obs_dim); // [m, obs_dim]
                let mut mb_actions = Vec::with_capacity(m * act_dim); // [m, act_dim]
                let mut mb_logprobs = Vec::with_capacity(m);
                let mut mb_advantages = Vec::with_capacity(m);
                let mut mb_returns = Vec::with_capacity(m);
                let mut mb_values = Vec::with_capacity(m);
                for &i in mb_inds {
                    mb_obs.extend_from_slice(&buffer.obs[i * obs_dim..(i + 1) * obs_dim]);
                    mb_actions.extend_from_slice(&buffer.actions[i * act_dim..(i + 1) * act_dim]);
                    mb_logprobs.push(buffer.logprobs[i]);
                    mb_advantages.push(b_advantages[i]);
                    mb_returns.push(b_returns[i]);
                    mb_values.push(buffer.values[i]);
                }
                if cfg.norm_adv && m > 1 {
                    let mean = mb_advantages.iter().sum::<f32>() / m as f32;
                    let var = mb_advantages
                        .iter()
                        .map(|a| (a - mean).powi(2))
                        .sum::<f32>()
                        / (m - 1) as f32;
                    let std = var.sqrt() + 1e-8;
                    mb_advantages
                        .iter_mut()
                        .for_each(|a| *a = (*a - mean) / std);
                }
                for (a, &i) in mb_advantages.iter_mut().zip(mb_inds) {
                    *a += buffer.advantage_bonus.get(i).copied().unwrap_or(0.0);
                }
                let dev = &Device::Cpu;
                let obs_t = self.obs_tensor(&mb_obs)?;
                let old_logp = Tensor::from_vec(mb_logprobs, m, dev)?;
                let adv = Tensor::from_vec(mb_advantages, m, dev)?;
                let ret = Tensor::from_vec(mb_returns, m, dev)?;
                let old_v = Tensor::from_vec(mb_values, m, dev)?;

                let (newlogprob, entropy) = self.log_prob_entropy(&obs_t, &mb_actions)?;
                let newvalue = self.critic.forward(&obs_t)?.squeeze(1)?;
                let logratio = (&newlogprob - &old_logp)?;
                let ratio = logratio.exp()?;
                // Diagnostics only (reported for the last epoch) unless they stop the epochs.
                let (approx_kl, clipfrac) =
                    if cfg.target_kl.is_some() || epoch + 1 == cfg.update_epochs {
                        let approx_kl = ((&ratio - 1.0)? - &logratio)?
                            .mean_all()?
                            .to_scalar::<f32>()?;
                        let clipped = (&ratio - 1.0)?
                            .abs()?
                            .gt(cfg.clip_coef as f64)?
                            .to_dtype(DType::F32)?;
                        (approx_kl, clipped.mean_all()?.to_scalar::<f32>()?)
                    } else {
                        (0.0, 0.0)
                    };

                let pg_loss1 = (adv.neg()? * &ratio)?;
                let pg_loss2 =
                    (adv.neg()? * ratio.clamp(1.0 - cfg.clip_coef, 1.0 + cfg.clip_coef)?)?;
                let pg_loss = pg_loss1.maximum(&pg_loss2)?.mean_all()?;

                let v_loss_unclipped = (&newvalue - &ret)?.sqr()?;
                let v_loss = if cfg.clip_vloss {
                    let v_clipped =
                        (&old_v + (&newvalue - &old_v)?.clamp(-cfg.clip_coef, cfg.clip_coef)?)?;
                    let v_loss_clipped = (v_clipped - &ret)?.sqr()?;
                    (v_loss_unclipped.maximum(&v_loss_clipped)?.mean_all()? * 0.5)?
                } else {
                    (v_loss_unclipped.mean_all()? * 0.5)?
                };
                let entropy_loss = entropy.mean_all()?;
                let loss = ((&pg_loss - (&entropy_loss * cfg.ent_coef as f64)?)?
                    + (&v_loss * cfg.vf_coef as f64)?)?;

                let mut grads = loss.backward()?;
                clip_grad_norm(&mut grads, &vars, cfg.max_grad_norm)?;
                self.opt.step(&grads)?;

                pl += pg_loss.to_scalar::<f32>()?;
                vl += v_loss.to_scalar::<f32>()?;
                ent += entropy_loss.to_scalar::<f32>()?;
                kl += approx_kl;
                cf += clipfrac;
                count += 1.0;
            }
            let count = f32::max(count, 1.0);
            stats.policy_loss = pl / count;
            stats.value_loss = vl / count;
            stats.entropy = ent / count;
            stats.approx_kl = kl / count;
            stats.clipfrac = cf / count;
            if let Some(target) = cfg.target_kl {
                if stats.approx_kl > target {
                    break 'epochs;
                }
            }
        }
        if cfg.norm_obs {
            // Only now: the rollout was acted on and is learnt from with the same statistics.
            self.obs_stats.update(&buffer.obs);
        }
        Ok(stats)
    }

    /// Behaviour cloning: `steps` minibatch steps of Adam raising the log-probability of
    /// `actions` (stored form, one per observation of `obs` = `[n * obs_dim]`), e.g. to
    /// start PPO from the policy a trainer's presses taught. The observation statistics
    /// first take in `obs`, so the clone acts on the scale PPO will see. Returns the mean
    /// log-probability of the last minibatch.
    pub fn imitate(
        &mut self,
        obs: &[f32],
        actions: &[Vec<f32>],
        steps: usize,
        minibatch: usize,
    ) -> Result<f32> {
        let n = actions.len();
        anyhow::ensure!(
            obs.len() == n * self.obs_dim,
            "{} observation values for {n} actions of obs_dim {}",
            obs.len(),
            self.obs_dim
        );
        if n == 0 {
            return Ok(0.0);
        }
        if self.cfg.norm_obs {
            self.obs_stats.update(obs);
        }
        self.opt.set_learning_rate(self.cfg.learning_rate);
        let vars = nets::sorted_vars(&self.varmap)?;
        let mut order: Vec<usize> = (0..n).collect();
        let mut last = 0.0;
        let mut at = n;
        for _ in 0..steps {
            if at + minibatch.max(1) > n {
                order.shuffle(&mut self.rng);
                at = 0;
            }
            let take = &order[at..(at + minibatch.max(1)).min(n)];
            at += take.len();
            let mut mb_obs = Vec::with_capacity(take.len() * self.obs_dim);
            let mut mb_actions = Vec::with_capacity(take.len());
            for &i in take {
                mb_obs.extend_from_slice(&obs[i * self.obs_dim..(i + 1) * self.obs_dim]);
                mb_actions.extend_from_slice(&actions[i]);
            }
            let obs_t = self.obs_tensor(&mb_obs)?;
            let (logp, _) = self.log_prob_entropy(&obs_t, &mb_actions)?;
            let mean_logp = logp.mean_all()?;
            let mut grads = mean_logp.neg()?.backward()?;
            clip_grad_norm(&mut grads, &vars, self.cfg.max_grad_norm)?;
            self.opt.step(&grads)?;
            last = mean_logp.to_scalar::<f32>()?;
        }
        Ok(last)
    }

    /// Actor, critic (and log-std) weights as safetensors. Optimiser moments are not saved:
    /// a restored agent restarts Adam from zero moments.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut tensors = nets::varmap_tensors(&self.varmap, "")?;
        tensors.extend(self.obs_stats.to_tensors("obs_norm")?);
        tensors.extend(self.return_stats.to_tensors("return_norm")?);
        nets::tensors_to_bytes(&tensors)
    }

    /// An agent with the weights saved by [`Ppo::to_bytes`].
    pub fn from_bytes(
        obs_dim: usize,
        action_space: ActionSpace,
        cfg: PpoConfig,
        seed: u64,
        bytes: &[u8],
    ) -> Result<Self> {
        let mut ppo = Ppo::new(obs_dim, action_space, cfg, seed)?;
        let tensors = nets::tensors_from_bytes(bytes)?;
        nets::load_varmap(&ppo.varmap, "", &tensors)?;
        ppo.obs_stats.load("obs_norm", &tensors)?;
        ppo.return_stats.load("return_norm", &tensors)?;
        Ok(ppo)
    }
}

/// Row-wise log-softmax of `[b, n]` logits. The same maths as `candle_nn::ops::log_softmax`,
/// but the per-row max and log-sum-exp are spread over the row by an outer product with a
/// row of ones instead of a broadcast subtraction, whose kernel (and its backward) cost more
/// than the rest of PPO's loss on rows of two logits. The max is only a shift for numerical
/// safety, so it is detached: log-softmax does not depend on it.
fn log_softmax_rows(logits: &Tensor) -> Result<Tensor> {
    let (_, n) = logits.dims2()?;
    let ones = Tensor::ones((1, n), logits.dtype(), logits.device())?;
    let max = logits.max_keepdim(1)?.detach();
    let shifted = (logits - max.matmul(&ones)?)?;
    let log_sum_exp = shifted.exp()?.sum_keepdim(1)?.log()?;
    Ok((shifted - log_sum_exp.matmul(&ones)?)?)
}

/// Scales all gradients so their global L2 norm is at most `max_norm` (torch's `clip_grad_norm_`).
fn clip_grad_norm(
    grads: &mut candle_core::backprop::GradStore,
    vars: &[candle_core::Var],
    max_norm: f32,
) -> Result<f32> {
    // Summed here rather than as tensor ops: two candle ops per variable cost more than the
    // copy on networks this small.
    let mut sq = 0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += g
                .flatten_all()?
                .to_vec1::<f32>()?
                .iter()
                .map(|x| f64::from(*x) * f64::from(*x))
                .sum::<f64>();
        }
    }
    let norm = sq.sqrt() as f32;
    let scale = max_norm / (norm + 1e-6);
    if scale < 1.0 {
        for v in vars {
            if let Some(g) = grads.get(v.as_tensor()) {
                let scaled = (g * scale as f64)?;
                grads.insert(v.as_tensor(), scaled);
            }
        }
    }
    Ok(norm)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_lay_on_by_name_and_refuse_unknown_names_wrong_types_and_ranges() {
        use crate::learn::settings::parse_settings;
        let base = PpoConfig::default();
        let settings =
            parse_settings(&["learning_rate=5e-4".into(), "norm_obs=true".into()]).unwrap();
        let tuned = base.with_settings(&settings).unwrap();
        assert_eq!(tuned.learning_rate, 5e-4);
        assert!(tuned.norm_obs);
        assert_eq!(tuned.num_envs, base.num_envs);
        let refusal = |pair: &str| {
            base.with_settings(&parse_settings(&[pair.to_string()]).unwrap())
                .unwrap_err()
        };
        assert!(refusal("lr=1e-3").contains("unknown PPO setting \"lr\""));
        assert!(refusal("num_envs=many").contains("wrong type"));
        assert!(refusal("num_envs=0").contains("num_envs must be 1-64"));
        // 4 envs x 128 steps cannot split into 1000 minibatches.
        assert!(refusal("num_minibatches=1000").contains("num_minibatches must be 1-512"));
        // 512 steps in 3 minibatches would leave a remnant of 2.
        assert!(refusal("num_minibatches=3").contains("must divide the batch"));
        assert!(refusal("gamma=1.5").contains("gamma"));
    }

    #[test]
    fn gae_handles_a_termination_and_a_time_limit_truncation() {
        // One env, 3 steps, γ = 0.5, λ = 0.5.
        // step 0: r=1, v=0.5, continues      → next value v1 = 2
        // step 1: r=0, v=2,   truncated; V(final obs)=4 → bootstrap 4, chain cut
        // step 2: r=1, v=1,   terminated     → no bootstrap
        let (adv, ret) = gae(
            &[1.0, 0.0, 1.0],
            &[0.5, 2.0, 1.0],
            &[false, false, true],
            &[false, true, false],
            &[0.0, 4.0, 0.0],
            &[10.0],
            1,
            0.5,
            0.5,
        );
        // δ2 = 1 − 1 = 0; A2 = 0.
        // δ1 = 0 + 0.5·4 − 2 = 0; A1 = 0 (no carry past the truncation).
        // δ0 = 1 + 0.5·2 − 0.5 = 1.5; A0 = 1.5 + 0.25·A1 = 1.5.
        let want = [1.5, 0.0, 0.0];
        for (a, w) in adv.iter().zip(want) {
            assert!((a - w).abs() < 1e-6, "{adv:?}");
        }
        assert!(
            (ret[0] - 2.0).abs() < 1e-6
                && (ret[1] - 2.0).abs() < 1e-6
                && (ret[2] - 1.0).abs() < 1e-6
        );
        // Same rollout without ends: last step bootstraps from next_values, the chain carries.
        let (adv, _) = gae(
            &[1.0, 0.0, 1.0],
            &[0.5, 2.0, 1.0],
            &[false; 3],
            &[false; 3],
            &[0.0; 3],
            &[10.0],
            1,
            0.5,
            0.5,
        );
        // δ2 = 1 + 5 − 1 = 5; δ1 = 0 + 0.5 − 2 = −1.5; A1 = −1.5 + 0.25·5 = −0.25;
        // δ0 = 1.5; A0 = 1.5 + 0.25·(−0.25) = 1.4375.
        for (a, w) in adv.iter().zip([1.4375, -0.25, 5.0]) {
            assert!((a - w).abs() < 1e-6, "{adv:?}");
        }
    }

    #[test]
    fn log_softmax_rows_matches_candle_with_its_gradient() {
        let data = [0.3f32, -1.2, 2.0, 0.0, 50.0, -50.0];
        let x = candle_core::Var::new(&data, &Device::Cpu).unwrap();
        let x2 = x.as_tensor().reshape((3, 2)).unwrap();
        let ours = log_softmax_rows(&x2).unwrap();
        let theirs = candle_nn::ops::log_softmax(&x2, candle_core::D::Minus1).unwrap();
        let (a, b) = (
            ours.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            theirs.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        for (a, b) in a.iter().zip(&b) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        let weights = Tensor::new(&[[1.0f32, 0.0], [0.5, 2.0], [0.0, 1.0]], &Device::Cpu).unwrap();
        let grad = |t: &Tensor| {
            let g = (t * &weights)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            g.get(x.as_tensor()).unwrap().to_vec1::<f32>().unwrap()
        };
        for (a, b) in grad(&ours).iter().zip(grad(&theirs)) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
    }

    #[test]
    fn a_gaussian_policy_samples_and_updates() {
        let space = ActionSpace::Continuous {
            low: vec![-1.0],
            high: vec![1.0],
        };
        let cfg = PpoConfig {
            num_envs: 2,
            num_steps: 8,
            num_minibatches: 2,
            ..PpoConfig::default()
        };
        let mut ppo = Ppo::new(3, space, cfg, 0).unwrap();
        let mut buf = RolloutBuffer::new(8, 2, 3, 1);
        for t in 0..8 {
            let obs = vec![0.1 * t as f32; 6];
            let b = ppo.act(&obs).unwrap();
            for e in 0..2 {
                let i = t * 2 + e;
                buf.obs[i * 3..i * 3 + 3].copy_from_slice(&obs[e * 3..e * 3 + 3]);
                buf.actions[i] = b.actions[e].to_stored()[0];
                buf.logprobs[i] = b.log_probs[e];
                buf.values[i] = b.values[e];
                buf.rewards[i] = buf.actions[i];
            }
        }
        let stats = ppo.update(&buf, 0.0).unwrap();
        assert!(stats.approx_kl.is_finite() && stats.entropy.is_finite());
        assert!(
            matches!(ppo.greedy_action(&[0.0; 3]).unwrap(), Action::Continuous(v) if v[0].abs() <= 1.0)
        );
    }

    #[test]
    fn an_advantage_bonus_moves_the_policy_toward_the_actions_it_favours() {
        // Zero reward everywhere: only the bonus (+1 for action 0, −1 for action 1, as Q
        // augmentation would give with Ĥ = (1, −1) and β = 1) can move the policy.
        let cfg = PpoConfig {
            num_envs: 4,
            num_steps: 16,
            num_minibatches: 2,
            ..PpoConfig::default()
        };
        let run = |bonus: bool| {
            let mut ppo = Ppo::new(2, ActionSpace::Discrete(2), cfg.clone(), 0).unwrap();
            let obs: Vec<f32> = (0..64 * 2).map(|i| ((i * 7) % 11) as f32 / 11.0).collect();
            for _ in 0..40 {
                let mut buf = RolloutBuffer::new(16, 4, 2, 1);
                let b = ppo.act(&obs).unwrap();
                buf.obs.copy_from_slice(&obs);
                for (i, a) in b.actions.iter().enumerate() {
                    buf.actions[i] = a.to_stored()[0];
                    buf.logprobs[i] = b.log_probs[i];
                    buf.values[i] = b.values[i];
                    if bonus {
                        buf.advantage_bonus[i] = if buf.actions[i] == 0.0 { 1.0 } else { -1.0 };
                    }
                }
                ppo.update(&buf, 0.0).unwrap();
            }
            let logits = ppo.actor_outputs(&obs[..2]).unwrap().remove(0);
            crate::learn::evaluative::softmax(&logits)[0]
        };
        let (without, with) = (run(false), run(true));
        assert!(
            (without - 0.5).abs() < 0.15,
            "P(action 0) without a bonus {without}"
        );
        assert!(
            with > 0.8,
            "P(action 0) with the bonus {with}, without {without}"
        );
    }

    #[test]
    fn imitation_makes_the_policy_choose_the_shown_actions() {
        // A rule on two inputs no untrained policy follows: action 0 when x0 > x1, else 2.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = 400;
        let obs: Vec<f32> = (0..2 * n).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
        let rule = |o: &[f32]| if o[0] > o[1] { 0 } else { 2 };
        let actions: Vec<Vec<f32>> = obs
            .chunks(2)
            .map(|o| Action::Discrete(rule(o)).to_stored())
            .collect();
        let mut ppo = Ppo::new(2, ActionSpace::Discrete(3), PpoConfig::default(), 0).unwrap();
        let agreement = |ppo: &Ppo| {
            obs.chunks(2)
                .filter(|o| matches!(ppo.greedy_action(o).unwrap(), Action::Discrete(a) if a == rule(o)))
                .count() as f32
                / n as f32
        };
        let before = agreement(&ppo);
        let logp = ppo.imitate(&obs, &actions, 300, 64).unwrap();
        let after = agreement(&ppo);
        assert!(before < 0.7, "untrained agreement {before}");
        assert!(after > 0.9, "agreement after cloning {after}");
        // Mean log-probability of the shown action, up from about ln(1/3) = −1.1.
        assert!(logp > -0.4, "log-probability {logp}");
        assert!(ppo.imitate(&obs[..3], &actions[..2], 1, 64).is_err());
    }
}
