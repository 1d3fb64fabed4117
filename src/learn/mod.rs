//! Learning: MLPs, the reward ensemble (Bradley–Terry), Ĥ and the TAMER family, PPO, rollouts, query selection, label schedule, simulated teachers.

pub mod defaults;
pub mod evaluative;
pub mod feedback_run;
pub mod hmodel;
pub mod learner;
pub mod nets;
pub mod ppo;
pub mod query;
pub mod reward;
pub mod rollout;
pub mod schedule;
pub mod segment;
pub mod settings;
pub mod teacher;

pub use defaults::{env_defaults, EnvDefaults};
pub use hmodel::{HConfig, HFitReport, HModel, HSample};
pub use learner::{
    Checkpoint, EvaluativeLearning, IterationReport, Learner, LearnerConfig, DISTIL_STEPS,
};
pub use ppo::{gae, Ppo, PpoConfig, RolloutBuffer, UpdateStats};
pub use query::{select_pairs, QuerySelection};
pub use reward::{
    bradley_terry_loss, bradley_terry_loss_per_pair, noise_rate_from_gold, FitReport, RewardConfig,
    RewardEnsemble,
};
pub use rollout::{
    evaluate, train_on_true_reward, Collected, Evaluation, RewardSource, Rollouts, TrueRewardRun,
};
pub use schedule::LabelSchedule;
pub use segment::{Preference, Segment};
pub use teacher::Teacher;

use std::sync::Once;

static PIN_THREADS: Once = Once::new();

/// Makes candle's CPU kernels use one thread unless `RAYON_NUM_THREADS` is already set.
///
/// candle reads the variable when it first sizes its thread pool; its default (all cores)
/// spins both cores of a small machine and was measured 4× slower on our tiny networks.
/// Idempotent; call it before the first tensor operation.
pub fn pin_compute_threads() {
    PIN_THREADS.call_once(|| {
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            std::env::set_var("RAYON_NUM_THREADS", "1");
        }
    });
}
