//! Per-environment default hyperparameters, all in one table: PPO's settings and the feedback segment length.

use super::ppo::PpoConfig;

/// What an experiment on an environment starts from unless its config says otherwise.
#[derive(Clone, Debug)]
pub struct EnvDefaults {
    pub ppo: PpoConfig,
    /// Steps per feedback segment (one clip): about 1–2 s of simulated time, long enough to
    /// judge, short enough that the two clips of a pair differ.
    pub segment_len: usize,
}

/// CleanRL's `ppo_continuous_action.py` settings: one batch of 2048 steps, 10 epochs of
/// 32 minibatches, no entropy bonus, observations and rewards normalised.
fn continuous() -> PpoConfig {
    PpoConfig {
        learning_rate: 3e-4,
        num_envs: 1,
        num_steps: 2048,
        num_minibatches: 32,
        update_epochs: 10,
        ent_coef: 0.0,
        total_timesteps: 1_000_000,
        norm_obs: true,
        norm_reward: true,
        ..PpoConfig::default()
    }
}

/// The defaults of `env_id`; CleanRL's discrete-action settings for an unknown id.
///
/// Figures quoted below are `clicker bench rl --env ID` (PPO on the hidden true reward,
/// seed 0, 20 greedy evaluation episodes) on the 2-core machine of the README.
pub fn env_defaults(env_id: &str) -> EnvDefaults {
    let (ppo, segment_len) = match env_id {
        // CleanRL's discrete defaults except the learning rate and budget. On the true
        // reward (2 s episodes) lr 2e-3 reached 500 by ~100k steps on seeds 0-2, lr 1e-3
        // one seed in three by 200k, CleanRL's 2.5e-4 stayed near 55; 200k steps leave PPO
        // time to follow a reward model that is still being refit. ent_coef 0.02: with 0.01
        // seed 1 collapsed onto an early r̂ in `bench learn` (500 / 9 / 500 for seeds 0-2).
        "cartpole" => (
            PpoConfig {
                total_timesteps: 200_000,
                learning_rate: 2e-3,
                ent_coef: 0.02,
                ..PpoConfig::default()
            },
            50,
        ),
        // rl-zoo's Pendulum-v1 settings without gSDE: γ 0.9, lr 1e-3, 4 envs × 1024 steps,
        // 10 epochs; normalised as CleanRL. 200k steps: −222 (256-step rollouts: −312).
        "pendulum" => (
            PpoConfig {
                learning_rate: 1e-3,
                num_envs: 4,
                num_steps: 1024,
                gamma: 0.9,
                total_timesteps: 200_000,
                ..continuous()
            },
            30,
        ),
        // Short episodes (50 steps): γ 0.9 and small rollouts; 100k steps reached −6.5.
        "reacher" => (
            PpoConfig {
                learning_rate: 1e-3,
                num_envs: 4,
                num_steps: 256,
                num_minibatches: 8,
                gamma: 0.9,
                total_timesteps: 200_000,
                ..continuous()
            },
            25,
        ),
        "mountaincar-continuous" => (
            PpoConfig {
                num_envs: 4,
                num_steps: 512,
                total_timesteps: 300_000,
                ..continuous()
            },
            50,
        ),
        "hopper" | "hopper-backflip" => (continuous(), 100),
        // Discrete tasks whose observations are far from unit scale.
        "mountaincar" => (
            PpoConfig {
                learning_rate: 1e-3,
                num_envs: 8,
                total_timesteps: 300_000,
                norm_obs: true,
                ..PpoConfig::default()
            },
            50,
        ),
        "acrobot" => (
            PpoConfig {
                learning_rate: 1e-3,
                total_timesteps: 300_000,
                norm_obs: true,
                ..PpoConfig::default()
            },
            25,
        ),
        "pick-place" => (
            PpoConfig {
                learning_rate: 1e-3,
                num_envs: 8,
                total_timesteps: 300_000,
                norm_obs: true,
                ..PpoConfig::default()
            },
            20,
        ),
        _ => (PpoConfig::default(), 50),
    };
    EnvDefaults { ppo, segment_len }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_registered_env_has_sane_defaults() {
        for id in crate::sim::ENV_IDS {
            let d = env_defaults(id);
            let env = crate::sim::make(id).expect("registered");
            assert!(
                d.segment_len >= 10 && d.segment_len <= env.feedback_horizon(),
                "{id}"
            );
            assert!(d.ppo.batch_size() >= d.ppo.num_minibatches, "{id}");
            assert!(d.ppo.total_timesteps >= d.ppo.batch_size(), "{id}");
            let continuous = matches!(
                env.action_space(),
                crate::sim::ActionSpace::Continuous { .. }
            );
            assert!(
                !continuous || d.ppo.norm_obs,
                "{id}: continuous tasks normalise"
            );
        }
    }
}
