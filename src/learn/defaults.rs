//! Per-environment default hyperparameters, all in one table: PPO's settings and the feedback segment length.

use super::hmodel::HConfig;
use super::ppo::PpoConfig;
use crate::config::CreditShape;

/// What an experiment on an environment starts from unless its config says otherwise.
#[derive(Clone, Debug)]
pub struct EnvDefaults {
    pub ppo: PpoConfig,
    /// Steps per feedback segment (one clip): about 1–2 s of simulated time, long enough to
    /// judge, short enough that the two clips of a pair differ.
    pub segment_len: usize,
    /// PPO's settings when it trains on the learned r̂ (`bench learn`, experiments); `ppo`
    /// stays what `bench rl` trains on the true reward with.
    pub learned_ppo: PpoConfig,
    /// The reward model sees actions (the paper's r̂(o, a)); when false r̂ depends on the
    /// observation only (`RewardConfig::use_actions`).
    pub reward_uses_actions: bool,
    /// Evaluative feedback: how a press's credit spreads over its window unless the
    /// experiment (`credit_shape`) or `bench learn --credit` says otherwise.
    pub credit_shape: CreditShape,
    /// Evaluative feedback: the Ĥ network and its fits.
    pub h: HConfig,
    /// Evaluative feedback: playback rate of watch clips, frames per second, unless the
    /// experiment (`watch_fps`) or `bench learn --watch-fps` says otherwise; `None`: real
    /// time (see [`watch_fps`]).
    pub watch_fps: Option<f32>,
}

/// The rate `env_id`'s watch clips play at by default: its [`EnvDefaults::watch_fps`], else
/// real time, `fps / clip_stride`.
pub fn watch_fps(env_id: &str, env: &dyn crate::sim::Env) -> f32 {
    env_defaults(env_id)
        .watch_fps
        .unwrap_or_else(|| env.fps() / env.clip_stride().max(1) as f32)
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
        // Learned-reward runs take 0.03 (below).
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
        // Segments of 60 steps (3 s, a whole swing): see the learned-reward settings below.
        "pendulum" => (
            PpoConfig {
                learning_rate: 1e-3,
                num_envs: 4,
                num_steps: 1024,
                gamma: 0.9,
                total_timesteps: 200_000,
                ..continuous()
            },
            60,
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
    // Learned-reward runs. Figures are `clicker bench learn --env ID --labels 100 --seed S`
    // (oracle teacher), seeds 0 / 1 / 2.
    let (learned_ppo, reward_uses_actions) = match env_id {
        // Before: −961 / −710 / −1069 (segments of 30 steps, r̂(o, a), r̂ rescaled by
        // norm_reward, lr 1e-3). On seed 0: norm_reward off −220 (r̂ is already normalised
        // per refit; rescaling it by a running return deviation spanning refits broke PPO),
        // then r̂(o) without actions −167 (the torque cost is 0.001·u², too small for 100
        // labels to resolve; the action inputs only added noise); seeds 1 / 2 −610 / −172.
        // 60-step segments (3 s, a whole swing) −154 / −141 / −248 (30: −167 / −610 / −172,
        // 100: seed 0 −836 with the old settings, seed 2 −841); then lr 5e-4: −181 / −172 / −183.
        // 400k steps did not help (seed 0, norm_reward on: −1396; off, 300k: −818).
        // Remeasured 18 Dec on the current tree (the worker's path changed since): −265.8 /
        // −161.3 / −267.0. Minibatches of 64 steps (rl-zoo's batch_size) instead of 128:
        // −181.9 / −125.3 / −203.0, seeds 3 / 4 −195.8 / −159.0 (mean of five −173.0).
        // Tried with them (`bench learn --set`), seeds 0-2 unless noted: lr 3e-4 −196.2 /
        // −186.6 / −171.0 but seeds 3 / 4 −233.7 / −192.0; lr 4e-4 −164.7 / −204.1 / −170.8,
        // seed 3 −574.8; lr 2e-4 −410.6 / −211.9 / −421.4; 250k steps −191.7 / −136.1 /
        // −190.9 but seed 3 −852.7; hidden 128 −172.5 / −132.8 / −214.4; 5 epochs −286.0 /
        // −137.8 / −210.4; 15 epochs seed 2 −682.6; 128 minibatches seed 2 −506.3.
        // After the machine-independence fix, seeds 0-9 by total_timesteps: 200k 4 of 10 at
        // −200 or better (median −313), 300k 6 of 10 (median −190), 400k 2 of seeds 0-4;
        // no trend, so 200k stays (true-reward PPO at 200k: 1 of seeds 0-4). init_log_std
        // −1 / −0.5: seed 0 −550 / −642.
        "pendulum" => (
            PpoConfig {
                learning_rate: 5e-4,
                norm_reward: false,
                num_minibatches: 64,
                ..ppo.clone()
            },
            false,
        ),
        // Before: −195 / −197 / − (r̂(o, a), 300k steps). r̂(o): −148 / −136 / − (the
        // hidden reward is the car's energy, a function of the state; reward accuracy
        // 0.98 on seed 0). 600k steps: −123 / −140 / −123; 900k: −120 / −136 (seeds 0, 1).
        // A first batch of half the labels: seed 0 −157. Also tried on seed 1 (600k): ent_coef
        // 0 −155, lr 5e-4 −148, γ 0.995 −151, 25-step segments −151, 100-step −138, 256-step
        // rollouts −151; norm_reward on −116.6, but seeds 0 / 2 then −141.7 / −115.2: no
        // setting tried has all three seeds at −120 (norm_reward on, 900k steps: seed 0 −126).
        // Remeasured on the current tree (the worker's path changed since; 600k steps, lr
        // 1e-3): −145.3 / −162.6 / −119.7, mean −142.5 (seed 0 at 900k −123.7, 1.2M −120.7).
        // Now lr 2e-3 and 900k steps: −116.1 / −139.1 / −125.1, mean −126.8 (r̂ is refit and
        // renormalised until the last labels, so PPO must keep re-adapting; at 1e-3 it lags;
        // lr 2e-3 at 600k: −146.0 / −143.4 / −137.4). In-memory harness (`oracle_run`, 600k)
        // on seed 0, none adopted: ent_coef 0.005 / 0.02 −126.7 / −127.6 (0.01: −125.9), lr
        // 5e-4 −128.0, τ 3·10⁵ −126.8, refits every 5 labels −127.5, uniform queries −126.3.
        "mountaincar" => (
            PpoConfig {
                learning_rate: 2e-3,
                total_timesteps: 900_000,
                ..ppo.clone()
            },
            false,
        ),
        // Before: 500 / 279.9 / 500 (r̂(o, a), ent_coef 0.02). r̂(o): 433.8 / 500 / 500 (the
        // hidden reward, 1 inside the success region, is of the state only); with ent_coef
        // 0.03 500 / 500 / 500 (seed 0 with 0.01: 434.4; 300k steps at 0.02 also reached
        // 500 / 500 / 500).
        "cartpole" => (
            PpoConfig {
                ent_coef: 0.03,
                ..ppo.clone()
            },
            false,
        ),
        // 700 labels. Before (CleanRL's continuous settings, ent_coef 0, 1M steps): seed 0
        // 4.2, falls at once; norm_reward off 5.2. At 300k steps: 237.4 (norm_reward off 5.2,
        // r̂(o) 61.7). ent_coef 0.01 at 300k: 956.9 / 1358.2 / 114.3, against `bench rl
        // --steps 300000` on the true reward 612.2 / 1475.7 / 305.6 (156 % / 92 % / 37 %).
        // At 1M steps with ent_coef 0.01 seed 0 falls back to 118.8: once the labels are in,
        // PPO has 700k steps to exploit a fixed r̂. So 300k steps, where r̂ is refit to the
        // last labels about as long as PPO trains on it.
        "hopper" => (
            PpoConfig {
                ent_coef: 0.01,
                total_timesteps: 300_000,
                ..ppo.clone()
            },
            true,
        ),
        _ => (ppo.clone(), true),
    };
    // Evaluative feedback. Figures are `clicker bench learn --env ID --feedback evaluative
    // --labels N --seed S` (the simulated teacher of REFERENCE §3), seeds 0 / 1 / 2 (3 / 4).
    // Gamma credit is classic TAMER's Gamma(2, 0.28 s) reaction delay: the posterior of which
    // frame a press was about, given the frames' time on screen (`CreditWindow::credit`).
    let gamma = CreditShape::Gamma {
        shape: 2.0,
        scale: 0.28,
    };
    let (credit_shape, h, watch_fps) = match env_id {
        // 1,000 presses at real time (30 fps). Uniform credit −165.1 / −118.9 / −200.0;
        // gamma −120.6 / −105.8 / −114.2 (−200.0 / −137.4) with Ĥ's lr 1e-3. lr 2e-3:
        // −103.8 / −111.8 / −112.4 (−154.3 / −115.5), mean of five −119.6 instead of −135.6
        // (uniform with 2e-3: −105.1 / −125.1 / −171.8). With the frame-time gamma credit and
        // Ĥ's L2 1e-3 (the defaults now): −104.3 / −125.4 / −113.7 (−123.9 / −133.5), mean
        // −120.1 (L2 1e-4: −130.5 / −116.1 / −107.0; lr 1e-3: −148.7 / −108.9 / −114.3).
        // Also tried with the old gamma credit: 600 or 900 steps per refit (−133.8 / −131.7 /
        // −115.2, −111.9 / −125.9 / −137.5), lr 3e-3 (−103.6 / −134.0 / −114.8), playback at
        // 10 / 15 fps (seed 1 −131.4 / −130.2).
        // With the credit re-weighed by Ĥ (the default since 18 Dec): −105.5 / −109.0 / −111.8.
        "mountaincar" => (
            gamma,
            HConfig {
                learning_rate: 2e-3,
                ..HConfig::default()
            },
            None,
        ),
        // 400 presses. At real time (50 fps) a credit window spans ~20–190 steps whose
        // actions flip every few steps, so most credited (s, a) carry the wrong label: uniform
        // 467.8 / 106.2 / 36.7 (69.0 / 31.7), gamma 85.5 / 335.2 / 30.5 (19.7 / 30.4), and no
        // Ĥ setting tried (lr, steps, refits, L2, width, softmax acting) balanced on most
        // seeds. Played at 1 frame/s, one step a second, the gamma posterior is two frames
        // wide: the judged step and the one before. The teacher judges about once a second
        // either way, so a press still costs ~1.25 s of watching (trainer time 500–526 s).
        // 1 fps with gamma and Ĥ's L2 1e-3 (the defaults): 464.8 / 500 / 176.5 (135.7 /
        // 478.2), mean 351; L2 1e-4 266.5 / 68.0 / 299.9, 3e-3 227.6 / 248.0 / 144.3; 2 fps
        // 180.3 / 97.8 / 341.9; 1 fps with the old gamma credit (no weight on the frame on
        // screen at the press) 343.2 / 36.1 / 87.3; softmax acting (T 0.3) 424.2 / 226.7 /
        // 163.9; Ĥ width 32 / 128, 600 steps a refit, refits every 10 presses: all lower.
        // Also tried at 1 fps (seeds 0 / 1 / 2, against 464.8 / 500 / 176.5, mean 380.4): clips
        // of 10 / 12 / 14 s 151.3 / 179.0 / 228.4, 500 / 371.4 / 89.4, 200.5 / 51.3 / 174.7; 4 s
        // seed 0 84.2; 0.75 fps seed 0 60.3; SABL 463.4 / 40.4 / 69.5; uniform credit 155.2 /
        // 44.4 / 74.0; Ĥ lr 2e-3 500 / 278.2 / 201.5, 5e-4 390.3 / 146.4 / 193.2; each press also
        // training the other action's head towards the opposite value (weight 1 / 0.5) 275.6 /
        // 116.0 / 500, 75.9 / 435.2 / 271.3.
        // On 20 seeds (0-19; a run takes 5 s) the defaults' mean is 244.6, and the failures
        // are of two kinds: the pole falls at θ ≈ +0.21 within 20-80 steps, or the cart runs
        // off the track after ~115 steps, in states the ~450 watched steps never showed. Means
        // of 20 seeds: an ensemble of 5 Ĥ networks 225.8 (seeds 0-9); input scale refreshed
        // at every fit instead of fixed at the first 281.3; no input scaling (seeds 0-9)
        // 311.7; refreshed scale with minibatches of 64 371.7 (444.3 / 479.9 / 500 on seeds
        // 0-2), but its neighbours are no better than the defaults — minibatches of 32 242.4,
        // of 128 224.6, 150 steps a refit 280.7, 600 steps 282.1 — so it is a lucky point of
        // a chaotic landscape, not a setting to adopt. Also on 20 seeds: the other action's head
        // trained towards the opposite value (weight 1 / 0.5) 250.7 / 214.5; playback at 0.5 /
        // 0.75 / 1.5 / 2 fps 310.9 / 176.2 / 233.5 / 239.6. Evaluating after every refit
        // shows why: seed 3 balances for 500 steps after 116 presses and falls to 65 twenty
        // presses later (once the agent balances, its actions alternate every step, so the
        // two frames a press is credited to often carry opposite actions), while seed 6 never
        // fits (weighted loss ~0.8 against 1.0 for Ĥ = 0).
        // With each press's credit re-weighed by Ĥ before a refit (`HConfig::credit_posterior_var`
        // 1.0, the default since 18 Dec): 500 / 500 / 55.5, mean of seeds 0-19 272.2 (244.5
        // without).
        "cartpole" => (gamma, HConfig::default(), Some(1.0)),
        // Deep TAMER's uniform window and real time elsewhere (not measured).
        _ => (CreditShape::Uniform, HConfig::default(), None),
    };
    EnvDefaults {
        ppo,
        segment_len,
        learned_ppo,
        reward_uses_actions,
        credit_shape,
        h,
        watch_fps,
    }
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
