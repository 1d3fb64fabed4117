//! Fixed-horizon rollouts that fill PPO's buffer and cut segments, and episodic evaluation.

use super::hmodel::HModel;
use super::ppo::{ActBatch, Ppo, PpoConfig, RolloutBuffer};
use super::reward::RewardEnsemble;
use super::segment::Segment;
use crate::sim::{self, Env};
use anyhow::Result;
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Which reward PPO is trained on.
pub enum RewardSource<'a> {
    /// The hidden true reward (for baselines and tests).
    True,
    /// The ensemble's r̂.
    Learned(&'a RewardEnsemble),
    /// Nothing but the shaping term (evaluative feedback alone, PPO on β·Ĥ).
    Zero,
}

/// How a rollout picks actions when not by PPO's own samples: a combination rule's choice
/// for the `n` observations `[n * obs_dim]`, with PPO's log-probabilities and values.
pub type ActFn<'a> = dyn FnMut(&mut Ppo, &[f32]) -> Result<ActBatch> + 'a;

/// TAMER+RL reward shaping: β·Ĥ(s, a) added to every step's reward.
#[derive(Clone, Copy)]
pub struct Shaping<'a> {
    pub h: &'a HModel,
    pub beta: f32,
}

/// One collect call's output.
pub struct Collected {
    pub buffer: RolloutBuffer,
    /// Segments completed during this call (partial ones carry over to the next).
    pub segments: Vec<Segment>,
    pub env_steps: usize,
    /// Mean true return of the fixed-horizon episodes that ended during this call.
    pub mean_true_episode_return: Option<f32>,
    /// What r̂ says an episode of this batch is worth: its mean predicted reward per step
    /// times the horizon (on r̂'s own scale). Beside the true return, a rise of this alone
    /// is the reward-hacking alarm. `None` when training on the true reward.
    pub mean_predicted_episode_return: Option<f32>,
    /// Mean |reward| per step before shaping (r̂, the true reward, or 0).
    pub reward_part_base: f32,
    /// Mean |β·Ĥ| per step; `None` without shaping.
    pub reward_part_shaping: Option<f32>,
}

/// One environment running fixed-horizon episodes, with its segment under construction.
struct Runner {
    env: Box<dyn Env>,
    obs: Vec<f32>,
    seed: u64,
    step: usize,
    episode_true_return: f32,
    partial: Segment,
}

fn empty_segment(seed: u64, start_step: usize, policy_version: i64) -> Segment {
    Segment {
        env_seed: seed,
        start_step,
        policy_version,
        observations: Vec::new(),
        actions: Vec::new(),
        true_rewards: Vec::new(),
        render_states: Vec::new(),
    }
}

/// `num_envs` environments running fixed-horizon episodes without early termination.
pub struct Rollouts {
    runners: Vec<Runner>,
    segment_len: usize,
    horizon: usize,
    obs_dim: usize,
    seeds: ChaCha8Rng,
}

impl Rollouts {
    pub fn new(env_id: &str, num_envs: usize, segment_len: usize, seed: u64) -> Result<Self> {
        if segment_len == 0 || num_envs == 0 {
            anyhow::bail!("rollouts need at least one env and segments of at least one step");
        }
        let mut seeds = ChaCha8Rng::seed_from_u64(seed);
        let mut runners = Vec::with_capacity(num_envs);
        let (mut horizon, mut obs_dim) = (0, 0);
        for _ in 0..num_envs {
            let mut env = sim::try_make(env_id)?;
            horizon = env.feedback_horizon();
            obs_dim = env.observation_dim();
            let s = seeds.next_u64();
            let obs = env.reset_feedback(s);
            runners.push(Runner {
                env,
                obs,
                seed: s,
                step: 0,
                episode_true_return: 0.0,
                partial: empty_segment(s, 0, 0),
            });
        }
        Ok(Rollouts {
            runners,
            segment_len,
            horizon,
            obs_dim,
            seeds,
        })
    }

    pub fn num_envs(&self) -> usize {
        self.runners.len()
    }

    /// Runs `ppo.config().num_steps` steps in every env with actions sampled from `ppo`.
    pub fn collect(
        &mut self,
        ppo: &mut Ppo,
        reward: RewardSource,
        policy_version: i64,
    ) -> Result<Collected> {
        self.collect_with(ppo, reward, policy_version, None, None)
    }

    /// [`Rollouts::collect`] with actions chosen by `act` (default: PPO's samples) and the
    /// reward shaped by β·Ĥ.
    pub fn collect_with(
        &mut self,
        ppo: &mut Ppo,
        reward: RewardSource,
        policy_version: i64,
        mut act: Option<&mut ActFn>,
        shaping: Option<Shaping>,
    ) -> Result<Collected> {
        let num_steps = ppo.config().num_steps;
        let num_envs = self.runners.len();
        let obs_dim = self.obs_dim;
        let act_dim = match ppo.action_space() {
            sim::ActionSpace::Discrete(_) => 1,
            sim::ActionSpace::Continuous { low, .. } => low.len(),
        };
        let mut buffer = RolloutBuffer::new(num_steps, num_envs, obs_dim, act_dim);
        let space = ppo.action_space().clone();
        let mut true_rewards = vec![0f32; num_steps * num_envs]; // [num_steps, num_envs]
        let mut segments = Vec::new();
        let mut episode_returns = Vec::new();
        let mut next_obs = vec![0f32; num_envs * obs_dim]; // [num_envs, obs_dim]
        for t in 0..num_steps {
            for (e, r) in self.runners.iter().enumerate() {
                next_obs[e * obs_dim..(e + 1) * obs_dim].copy_from_slice(&r.obs);
            }
            let batch = match act.as_mut() {
                Some(f) => f(ppo, &next_obs)?,
                None => ppo.act(&next_obs)?,
            };
            let mut final_obs: Vec<(usize, Vec<f32>)> = Vec::new();
            for (e, runner) in self.runners.iter_mut().enumerate() {
                let i = t * num_envs + e;
                let action = &batch.actions[e];
                let stored = action.to_stored();
                buffer.obs[i * obs_dim..(i + 1) * obs_dim].copy_from_slice(&runner.obs);
                buffer.actions[i * act_dim..(i + 1) * act_dim].copy_from_slice(&stored);
                buffer.logprobs[i] = batch.log_probs[e];
                buffer.values[i] = batch.values[e];
                if runner.partial.is_empty() {
                    runner.partial = empty_segment(runner.seed, runner.step, policy_version);
                }
                runner
                    .partial
                    .render_states
                    .push(runner.env.render_state_acting(action));
                let tr = runner.env.step(action);
                runner
                    .partial
                    .observations
                    .push(std::mem::replace(&mut runner.obs, tr.obs));
                // Segments keep the action the env applied (clipped to the box), which is
                // what a person sees and the reward model should judge; PPO's buffer keeps
                // the unclipped sample its log-probability belongs to.
                runner.partial.actions.push(space.clip_stored(&stored));
                runner.partial.true_rewards.push(tr.reward);
                true_rewards[i] = tr.reward;
                runner.episode_true_return += tr.reward;
                runner.step += 1;
                if runner.partial.len() == self.segment_len {
                    segments.push(std::mem::replace(
                        &mut runner.partial,
                        empty_segment(0, 0, 0),
                    ));
                }
                if runner.step >= self.horizon {
                    buffer.truncated[i] = true;
                    final_obs.push((i, runner.obs.clone()));
                    episode_returns.push(runner.episode_true_return);
                    // A remainder shorter than a segment is dropped with the episode.
                    runner.partial = empty_segment(0, 0, 0);
                    runner.seed = self.seeds.next_u64();
                    runner.obs = runner.env.reset_feedback(runner.seed);
                    runner.step = 0;
                    runner.episode_true_return = 0.0;
                }
            }
            if !final_obs.is_empty() {
                let flat: Vec<f32> = final_obs
                    .iter()
                    .flat_map(|(_, o)| o.iter().copied())
                    .collect();
                for ((i, _), v) in final_obs.iter().zip(ppo.values(&flat)?) {
                    buffer.final_values[*i] = v;
                }
            }
        }
        for (e, r) in self.runners.iter().enumerate() {
            next_obs[e * obs_dim..(e + 1) * obs_dim].copy_from_slice(&r.obs);
        }
        buffer.next_values = ppo.values(&next_obs)?;
        // Judged on the applied (clipped) actions, as the segments r̂ and Ĥ were fit on.
        let applied: Vec<Vec<f32>> = buffer
            .stored_actions()
            .iter()
            .map(|a| space.clip_stored(a))
            .collect();
        buffer.rewards = match reward {
            RewardSource::True => true_rewards,
            RewardSource::Learned(ensemble) => ensemble.predict_rows(&buffer.obs, &applied)?,
            RewardSource::Zero => vec![0.0; applied.len()],
        };
        let mean_abs = |v: &[f32]| v.iter().map(|x| x.abs()).sum::<f32>() / v.len().max(1) as f32;
        let reward_part_base = mean_abs(&buffer.rewards);
        let mean_predicted_return = match reward {
            RewardSource::Learned(_) if !buffer.rewards.is_empty() => Some(
                buffer.rewards.iter().sum::<f32>() / buffer.rewards.len() as f32
                    * self.horizon as f32,
            ),
            _ => None,
        };
        let reward_part_shaping = match shaping {
            Some(Shaping { h, beta }) => {
                let bonus: Vec<f32> = h
                    .predict(&buffer.obs, &applied)?
                    .into_iter()
                    .map(|x| beta * x)
                    .collect();
                for (r, b) in buffer.rewards.iter_mut().zip(&bonus) {
                    *r += b;
                }
                Some(mean_abs(&bonus))
            }
            None => None,
        };
        let mean_true_episode_return = if episode_returns.is_empty() {
            None
        } else {
            Some(episode_returns.iter().sum::<f32>() / episode_returns.len() as f32)
        };
        Ok(Collected {
            buffer,
            segments,
            env_steps: num_steps * num_envs,
            mean_true_episode_return,
            mean_predicted_episode_return: mean_predicted_return,
            reward_part_base,
            reward_part_shaping,
        })
    }
}

/// Evaluation returns of the namesake task.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Evaluation {
    pub mean_return: f32,
    pub returns: Vec<f32>,
}

/// Runs `episodes` episodes with greedy actions, summing `episode_reward` until `terminated`
/// or the time limit (the gymnasium view, e.g. CartPole-v1's 0–500).
pub fn evaluate(env_id: &str, ppo: &Ppo, episodes: usize, seed: u64) -> Result<Evaluation> {
    evaluate_with(env_id, episodes, seed, |obs| ppo.greedy_action(obs))
}

/// [`evaluate`] acting by `choose` (e.g. a combination rule's greedy choice).
pub fn evaluate_with(
    env_id: &str,
    episodes: usize,
    seed: u64,
    mut choose: impl FnMut(&[f32]) -> Result<sim::Action>,
) -> Result<Evaluation> {
    let mut env = sim::try_make(env_id)?;
    let mut seeds = ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_E7A1);
    let mut returns = Vec::with_capacity(episodes);
    for _ in 0..episodes {
        let mut obs = env.reset(seeds.next_u64());
        let mut total = 0.0;
        for _ in 0..env.max_episode_steps() {
            let tr = env.step(&choose(&obs)?);
            total += tr.episode_reward;
            obs = tr.obs;
            if tr.terminated {
                break;
            }
        }
        returns.push(total);
    }
    let mean_return = returns.iter().sum::<f32>() / returns.len().max(1) as f32;
    Ok(Evaluation {
        mean_return,
        returns,
    })
}

/// A PPO run on an environment's hidden true reward (baselines, `bench rl`, tests).
pub struct TrueRewardRun {
    pub ppo: Ppo,
    pub env_steps: usize,
    /// Seconds spent acting and stepping environments.
    pub collect_s: f64,
    /// Seconds spent in PPO's gradient epochs.
    pub update_s: f64,
}

/// Trains a fresh PPO agent with `cfg` on `env_id`'s true reward for `cfg.total_timesteps`.
pub fn train_on_true_reward(env_id: &str, cfg: PpoConfig, seed: u64) -> Result<TrueRewardRun> {
    let env = sim::try_make(env_id)?;
    let total = cfg.total_timesteps.max(1);
    let mut ppo = Ppo::new(env.observation_dim(), env.action_space(), cfg, seed)?;
    // Segments are not used here: cut them once per episode.
    let mut rollouts = Rollouts::new(env_id, ppo.config().num_envs, env.feedback_horizon(), seed)?;
    let (mut env_steps, mut collect_s, mut update_s) = (0, 0.0, 0.0);
    while env_steps < total {
        let phase = std::time::Instant::now();
        let collected = rollouts.collect(&mut ppo, RewardSource::True, 0)?;
        collect_s += phase.elapsed().as_secs_f64();
        env_steps += collected.env_steps;
        let phase = std::time::Instant::now();
        ppo.update(&collected.buffer, env_steps as f32 / total as f32)?;
        update_s += phase.elapsed().as_secs_f64();
    }
    Ok(TrueRewardRun {
        ppo,
        env_steps,
        collect_s,
        update_s,
    })
}
