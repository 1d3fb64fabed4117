//! Benchmarks that print JSON figures: `bench learn` runs the whole loop through HTTP with a simulated teacher (pairs), or in memory with simulated pair and press teachers (evaluative feedback).

use crate::app::App;
use crate::config::{
    BetaSchedule, Combination, Config, CreditShape, ExperimentConfig, FeedbackMode, Secret,
    SilenceModel,
};
use crate::http::new_token;
use crate::learn::evaluative::EvaluativeTeacher;
use crate::learn::feedback_run::{
    simulate_feedback, train_expert, FeedbackRunConfig, LatePresses, SECONDS_PER_PAIR,
};
use crate::learn::settings::parse_settings;
use crate::learn::{EvaluativeLearning, LearnerConfig, Teacher};
use crate::oracle::{run_oracle, OracleOptions, OracleTeacher};
use crate::sim::ActionSpace;
use anyhow::{bail, ensure, Context};
use serde::Serialize;
use serde_json::Value;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, Clone)]
pub struct LearnBenchOptions {
    pub env: String,
    /// Pair labels (`pairs`, `both`) or presses (`evaluative`).
    pub labels: usize,
    pub seed: u64,
    /// PPO budget; the environment's default when `None`.
    pub total_timesteps: Option<u64>,
    /// `name=value` PPO settings laid over the environment's learned-reward defaults.
    pub ppo: Vec<String>,
    /// `name=value` reward-model settings laid over the environment's defaults.
    pub reward: Vec<String>,
    /// The pair teacher.
    pub teacher: Teacher,
    pub feedback: FeedbackMode,
    /// How evaluative feedback is given and learnt from; must be `None` for `pairs`.
    pub evaluative: Option<EvaluativeBench>,
}

/// The settings of `bench learn --feedback evaluative|both`.
#[derive(Debug, Clone, PartialEq)]
pub struct EvaluativeBench {
    /// Presses for `both` (`--presses`); `None`: as many as pairs. Must be `None` for
    /// `evaluative`, whose presses are `--labels`.
    pub presses: Option<usize>,
    /// `None`: tamer for `evaluative`, reward shaping for `both`.
    pub rule: Option<Rule>,
    /// `None`: the env's default (`learn::defaults`).
    pub credit: Option<Credit>,
    /// Playback rate of the watched clips; `None`: the env's default (`learn::defaults`:
    /// 1 frame/s on cartpole, else real time, `fps / clip_stride`).
    pub watch_fps: Option<f32>,
    pub watch_seconds: f32,
    /// β: its start, or its constant value.
    pub beta: f32,
    /// β falls linearly from `beta` to 0 over PPO's budget (else it stays constant).
    pub beta_decay: bool,
    /// SABL: silence is a weak label from the trainer's estimated feedback rates.
    pub sabl: bool,
    /// TAMER+RL on the MDP reward: PPO's base reward is the env's own plus β·Ĥ.
    pub env_reward: bool,
    /// `both` only: every press first, then PPO from Ĥ's policy (see
    /// [`FeedbackRunConfig::presses_first`]).
    pub presses_first: bool,
    /// What becomes of the simulated trainer's presses after a clip's end.
    pub late_presses: LatePresses,
}

impl Default for EvaluativeBench {
    fn default() -> Self {
        EvaluativeBench {
            presses: None,
            rule: None,
            credit: None,
            watch_fps: None,
            watch_seconds: 8.0,
            beta: 1.0,
            beta_decay: false,
            sabl: false,
            env_reward: false,
            presses_first: false,
            late_presses: LatePresses::Lost,
        }
    }
}

/// How Ĥ is combined with the agent (REFERENCE §2), by its CLI name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rule {
    Tamer,
    RewardShaping,
    ActionBiasing,
    ControlSharing,
    QAugmentation,
    PolicyShaping,
}

impl Rule {
    pub const NAMES: &'static str =
        "tamer, reward_shaping, action_biasing, control_sharing, q_augmentation, policy_shaping";

    pub fn parse(name: &str) -> anyhow::Result<Rule> {
        Ok(match name {
            "tamer" => Rule::Tamer,
            "reward_shaping" => Rule::RewardShaping,
            "action_biasing" => Rule::ActionBiasing,
            "control_sharing" => Rule::ControlSharing,
            "q_augmentation" => Rule::QAugmentation,
            "policy_shaping" => Rule::PolicyShaping,
            _ => bail!("--rule must be one of {}; got {name:?}", Rule::NAMES),
        })
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Rule::Tamer => "tamer",
            Rule::RewardShaping => "reward_shaping",
            Rule::ActionBiasing => "action_biasing",
            Rule::ControlSharing => "control_sharing",
            Rule::QAugmentation => "q_augmentation",
            Rule::PolicyShaping => "policy_shaping",
        }
    }

    /// The rule with its constants ([`Combination::named`]; every rule's name is one of
    /// its, which a test checks).
    pub fn combination(self) -> Combination {
        Combination::named(self.as_str()).unwrap_or(Combination::RewardShaping)
    }
}

/// How a press's credit spreads over its window (4.0 s to 0.2 s before it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Credit {
    /// Deep TAMER's equal weights.
    Uniform,
    /// Classic TAMER's Gamma(2, 0.28 s) reaction delay.
    Gamma,
}

impl Credit {
    pub fn parse(name: &str) -> anyhow::Result<Credit> {
        Ok(match name {
            "uniform" => Credit::Uniform,
            "gamma" => Credit::Gamma,
            _ => bail!("--credit must be uniform or gamma; got {name:?}"),
        })
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Credit::Uniform => "uniform",
            Credit::Gamma => "gamma",
        }
    }

    /// The CLI name of a shape: any gamma is `gamma`.
    pub fn of_shape(shape: CreditShape) -> Credit {
        match shape {
            CreditShape::Uniform => Credit::Uniform,
            CreditShape::Gamma { .. } => Credit::Gamma,
        }
    }

    pub fn shape(self) -> CreditShape {
        match self {
            Credit::Uniform => CreditShape::Uniform,
            Credit::Gamma => CreditShape::Gamma {
                shape: 2.0,
                scale: 0.28,
            },
        }
    }
}

/// `pairs`, `evaluative` or `both`, as `--feedback` names them.
pub fn parse_feedback(name: &str) -> anyhow::Result<FeedbackMode> {
    Ok(match name {
        "pairs" => FeedbackMode::Pairs,
        "evaluative" => FeedbackMode::Evaluative,
        "both" => FeedbackMode::Both,
        _ => bail!("--feedback must be pairs, evaluative or both; got {name:?}"),
    })
}

/// The one JSON line `clicker bench learn` prints. `labels` counts what `--labels` counts:
/// pair labels for `pairs` and `both`, presses for `evaluative`.
#[derive(Debug, Clone, Serialize)]
pub struct LearnBenchReport {
    pub env: String,
    pub feedback: &'static str,
    pub labels: usize,
    pub seed: u64,
    pub mean_true_return: Option<f64>,
    pub eval_episodes: usize,
    pub env_steps: i64,
    pub wall_s: f64,
    /// Simulated human time: 4 s per pair label plus the seconds of clips watched.
    pub trainer_seconds: f64,
    /// Pairs only: how often the final r̂ orders stored segments as their true returns do.
    pub reward_accuracy: Option<f64>,
    #[serde(flatten)]
    pub evaluative: Option<EvaluativeReport>,
}

/// The fields `bench learn --feedback evaluative|both` adds.
#[derive(Debug, Clone, Serialize)]
pub struct EvaluativeReport {
    pub presses: usize,
    pub pairs: usize,
    pub rule: &'static str,
    pub credit: &'static str,
    pub watch_fps: f32,
    pub watch_seconds: f32,
    pub beta: f32,
    pub beta_decay: bool,
    pub sabl: bool,
    pub env_reward: bool,
    pub presses_first: bool,
    /// lost | spill | spill-cut: the simulated trainer's presses after a clip's end.
    pub late_presses: &'static str,
    /// With `presses_first`: the fraction of watched states where PPO, once cloned from Ĥ,
    /// picks Ĥ's action.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub distilled_agreement: Option<f32>,
    /// The simulated teacher's expert: mean true return over the same evaluation episodes.
    pub expert_return: f64,
    /// Of `wall_s`: training the expert.
    pub expert_s: f64,
    /// Refits of Ĥ.
    pub h_refits: usize,
}

/// A data directory under the system temp dir, removed on drop.
pub(crate) struct TempDataDir(pub(crate) std::path::PathBuf);

impl Drop for TempDataDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Starts a server on a random port with a fresh database, runs the teacher against it
/// through HTTP until the experiment has its labels and has spent its training budget.
pub async fn learn(options: LearnBenchOptions) -> anyhow::Result<LearnBenchReport> {
    crate::sim::try_make(&options.env)?;
    ensure!(options.labels > 0, "--labels must be at least 1");
    if options.feedback != FeedbackMode::Pairs {
        let plan = EvaluativePlan::new(&options)?;
        return tokio::task::spawn_blocking(move || learn_in_memory(options, plan))
            .await
            .context("the in-memory run panicked")?;
    }
    ensure!(
        options.evaluative.is_none(),
        "--presses, --rule, --credit, --watch-fps, --watch-seconds, --beta, --beta-decay, --sabl, \
         --env-reward, --presses-first and --late-presses apply to --feedback evaluative or both"
    );
    let ppo = parse_settings(&options.ppo).map_err(anyhow::Error::msg)?;
    let reward = parse_settings(&options.reward).map_err(anyhow::Error::msg)?;
    let started = Instant::now();
    let dir = TempDataDir(std::env::temp_dir().join(format!("clicker-bench-{}", new_token())));
    let experiment = ExperimentConfig {
        seed: options.seed,
        ppo,
        reward,
        total_labels: Some(options.labels),
        total_timesteps: options.total_timesteps,
        // The teacher answers before PPO goes on, so the figure is reproducible from the seed.
        lockstep_labels: true,
        // Periodic evaluations only feed the dashboard; the figure is the final evaluation.
        eval_every_iterations: 1_000_000,
        ..ExperimentConfig::default()
    };
    let eval_episodes = experiment.final_eval_episodes;
    let config = Config {
        bind: "127.0.0.1:0".parse()?,
        data_dir: dir.0.clone(),
        admin_token: Some(Secret::new(new_token())),
        default_env: Some(options.env.clone()),
        default_experiment: experiment,
        ..Config::default()
    };
    let app = App::start(config).await?;
    let url = app.url();
    let admin_token = app.admin_token.expose().to_string();
    let stop = Arc::new(AtomicBool::new(false));
    let mut oracle = Some(tokio::spawn(run_oracle(
        OracleOptions {
            url: url.clone(),
            admin_token: admin_token.clone(),
            teacher: OracleTeacher::Pairs(options.teacher),
            experiment: Some(1),
            max_labels: Some(options.labels),
            idle_timeout: None,
            delay: Duration::ZERO,
            seed: options.seed,
            expert: None,
            spill: false,
            real_time: false,
        },
        stop.clone(),
    )));
    let http = reqwest::Client::new();
    let experiment = loop {
        let value: Value = http
            .get(format!("{url}/api/v1/experiments/1"))
            .bearer_auth(&admin_token)
            .send()
            .await?
            .json()
            .await?;
        match value["status"].as_str() {
            Some("finished") => break value,
            Some("failed") => bail!("the experiment failed: {}", value["error"]),
            _ => {}
        }
        if oracle.as_ref().is_some_and(|o| o.is_finished()) {
            // The oracle stops by itself after its last label, or early on an error.
            if let Some(done) = oracle.take() {
                done.await
                    .context("the oracle task panicked")?
                    .context("the oracle failed")?;
            }
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    stop.store(true, Ordering::SeqCst);
    if let Some(running) = oracle {
        running
            .await
            .context("the oracle task panicked")?
            .context("the oracle failed")?;
    }
    app.shutdown().await?;
    let labels = experiment["labels"].as_u64().unwrap_or(0) as usize;
    Ok(LearnBenchReport {
        env: options.env,
        feedback: FeedbackMode::Pairs.as_str(),
        labels,
        seed: options.seed,
        mean_true_return: experiment["final_mean_true_return"].as_f64(),
        eval_episodes,
        env_steps: experiment["env_steps"].as_i64().unwrap_or(0),
        wall_s: started.elapsed().as_secs_f64(),
        trainer_seconds: labels as f64 * SECONDS_PER_PAIR,
        reward_accuracy: experiment["reward_accuracy"].as_f64(),
        evaluative: None,
    })
}

/// A checked `bench learn --feedback evaluative|both`: what to give and how to learn.
#[derive(Debug, Clone)]
struct EvaluativePlan {
    cfg: LearnerConfig,
    run: FeedbackRunConfig,
    rule: Rule,
    settings: EvaluativeBench,
}

impl EvaluativePlan {
    /// Checks every option before anything slow runs.
    fn new(options: &LearnBenchOptions) -> anyhow::Result<EvaluativePlan> {
        let env = crate::sim::try_make(&options.env)?;
        let settings = options.evaluative.clone().unwrap_or_default();
        let both = options.feedback == FeedbackMode::Both;
        let (presses, pairs) = if both {
            let presses = settings.presses.unwrap_or(options.labels);
            ensure!(
                presses > 0,
                "--presses must be at least 1 (for pairs alone use --feedback pairs)"
            );
            (presses, options.labels)
        } else {
            ensure!(
                settings.presses.is_none(),
                "--presses is for --feedback both; with evaluative, --labels counts the presses"
            );
            (options.labels, 0)
        };
        let rule = settings.rule.unwrap_or(if both {
            Rule::RewardShaping
        } else {
            Rule::Tamer
        });
        ensure!(
            !(both && rule == Rule::Tamer),
            "--rule tamer acts on Ĥ alone and trains no policy on the pairs' r̂: with \
             --feedback both use reward_shaping, action_biasing, control_sharing or policy_shaping"
        );
        if matches!(env.action_space(), ActionSpace::Continuous { .. }) {
            ensure!(
                !matches!(rule, Rule::ActionBiasing | Rule::PolicyShaping),
                "--rule {} needs discrete actions; {} has continuous ones (use tamer, \
                 reward_shaping or control_sharing)",
                rule.as_str(),
                options.env
            );
        }
        ensure!(
            both || settings.env_reward
                || !matches!(
                    rule,
                    Rule::ActionBiasing | Rule::ControlSharing | Rule::PolicyShaping
                ),
            "--rule {} uses Ĥ only to choose the actions of a policy PPO trains on a reward, \
             and presses alone give it none: add --env-reward, use --feedback both, or \
             --rule tamer, reward_shaping or q_augmentation",
            rule.as_str()
        );
        if settings.presses_first {
            ensure!(
                both,
                "--presses-first orders the two kinds of --feedback both; {} has one",
                options.feedback.as_str()
            );
            ensure!(
                matches!(env.action_space(), ActionSpace::Discrete(_)),
                "--presses-first starts PPO by cloning argmax Ĥ, which needs discrete actions; \
                 {} has continuous ones",
                options.env
            );
        }
        if settings.env_reward {
            ensure!(
                !both,
                "--env-reward is for --feedback evaluative: with both, PPO's base reward is the pairs' r̂"
            );
            ensure!(
                rule != Rule::Tamer,
                "--env-reward needs a rule that trains PPO on the MDP reward; tamer trains none \
                 (use reward_shaping, action_biasing, control_sharing or policy_shaping)"
            );
        }
        ensure!(
            !(settings.beta_decay && rule == Rule::Tamer),
            "--beta-decay decays Ĥ's weight against PPO's policy; --rule tamer has no PPO to weigh it against"
        );
        ensure!(
            settings.beta.is_finite() && settings.beta >= 0.0,
            "--beta must be a number ≥ 0; got {}",
            settings.beta
        );
        ensure!(
            settings.watch_seconds.is_finite()
                && settings.watch_seconds > 0.0
                && settings.watch_seconds <= 600.0,
            "--watch-seconds must be in (0, 600]; got {}",
            settings.watch_seconds
        );
        let watch_fps = settings
            .watch_fps
            .unwrap_or_else(|| crate::learn::defaults::watch_fps(&options.env, env.as_ref()));
        ensure!(
            watch_fps.is_finite() && (0.1..=240.0).contains(&watch_fps),
            "--watch-fps must be 0.1-240 frames per second; got {watch_fps}"
        );
        let watch_steps = (settings.watch_seconds * watch_fps).round() as usize;
        ensure!(
            watch_steps >= 1,
            "--watch-seconds {} at {watch_fps} fps shows no frame",
            settings.watch_seconds
        );
        let mut cfg = LearnerConfig::for_env(&options.env, options.seed);
        let ppo = parse_settings(&options.ppo).map_err(anyhow::Error::msg)?;
        cfg.ppo = cfg.ppo.with_settings(&ppo).map_err(anyhow::Error::msg)?;
        let reward = parse_settings(&options.reward).map_err(anyhow::Error::msg)?;
        cfg.reward = cfg
            .reward
            .with_settings(&reward)
            .map_err(anyhow::Error::msg)?;
        if let Some(steps) = options.total_timesteps {
            ensure!(steps > 0, "--timesteps must be at least 1");
            cfg.ppo.total_timesteps = usize::try_from(steps).context("--timesteps is too large")?;
        }
        let beta = if settings.beta_decay {
            BetaSchedule::Linear {
                initial: settings.beta,
                steps: cfg.ppo.total_timesteps as u64,
            }
        } else {
            BetaSchedule::Constant {
                initial: settings.beta,
            }
        };
        let mut ev = EvaluativeLearning::new(&options.env, rule.combination(), beta);
        if let Some(credit) = settings.credit {
            ev.credit_shape = credit.shape();
        }
        let credit = Credit::of_shape(ev.credit_shape);
        ev.silence = if settings.sabl {
            SilenceModel::Sabl
        } else {
            SilenceModel::Ignore
        };
        ev.use_env_reward = settings.env_reward;
        cfg.evaluative = Some(ev);
        let run = FeedbackRunConfig {
            presses,
            pairs,
            watch_steps,
            display_fps: watch_fps,
            refit_every_presses: 20,
            refit_every_pairs: 10,
            eval_episodes: ExperimentConfig::default().final_eval_episodes,
            presses_first: settings.presses_first,
            late_presses: settings.late_presses,
        };
        Ok(EvaluativePlan {
            cfg,
            run,
            rule,
            settings: EvaluativeBench {
                watch_fps: Some(watch_fps),
                credit: Some(credit),
                ..settings
            },
        })
    }
}

/// The `f64` that prints as `x` does (8.4, not 8.399999618530273).
fn shortest_f64(x: f32) -> f64 {
    x.to_string().parse().unwrap_or(f64::from(x))
}

/// `bench learn --feedback evaluative|both`: trains the simulated teacher's expert on the
/// true reward, then runs the worker's `Learner` in memory with the teachers answering at
/// once (the watched time is counted, not waited out).
fn learn_in_memory(
    options: LearnBenchOptions,
    plan: EvaluativePlan,
) -> anyhow::Result<LearnBenchReport> {
    let started = Instant::now();
    let expert = train_expert(&options.env, options.seed)
        .with_context(|| format!("training the expert for {}", options.env))?;
    let expert_s = started.elapsed().as_secs_f64();
    let eval_seed = options.seed.wrapping_add(1000);
    let expert_return =
        crate::learn::evaluate(&options.env, &expert, plan.run.eval_episodes, eval_seed)?
            .mean_return;
    let out = simulate_feedback(
        plan.cfg,
        &plan.run,
        &options.teacher,
        &EvaluativeTeacher::default(),
        Some(&expert),
    )?;
    let labels = match options.feedback {
        FeedbackMode::Evaluative => out.presses,
        _ => out.pairs,
    };
    Ok(LearnBenchReport {
        env: options.env,
        feedback: options.feedback.as_str(),
        labels,
        seed: options.seed,
        mean_true_return: Some(shortest_f64(out.evaluation.mean_return)),
        eval_episodes: plan.run.eval_episodes,
        env_steps: out.env_steps as i64,
        wall_s: started.elapsed().as_secs_f64(),
        trainer_seconds: out.trainer_seconds,
        reward_accuracy: None,
        evaluative: Some(EvaluativeReport {
            presses: out.presses,
            pairs: out.pairs,
            rule: plan.rule.as_str(),
            credit: plan.settings.credit.map_or("uniform", Credit::as_str),
            watch_fps: plan.run.display_fps,
            watch_seconds: plan.settings.watch_seconds,
            beta: plan.settings.beta,
            beta_decay: plan.settings.beta_decay,
            sabl: plan.settings.sabl,
            env_reward: plan.settings.env_reward,
            presses_first: plan.run.presses_first,
            late_presses: plan.run.late_presses.as_str(),
            distilled_agreement: out.distilled_agreement,
            expert_return: shortest_f64(expert_return),
            expert_s,
            h_refits: out.h_refits,
        }),
    })
}

/// What `clicker bench rl` runs.
#[derive(Debug, Clone)]
pub struct RlBenchOptions {
    pub env: String,
    /// Env steps of training; the environment's default PPO budget when `None`.
    pub steps: Option<usize>,
    pub seed: u64,
    /// PPO hyperparameters overriding the environment's defaults, `name=value` with
    /// CleanRL's names (e.g. `num_envs=8`).
    pub overrides: Vec<String>,
}

/// The one JSON line `clicker bench rl` prints.
#[derive(Debug, Clone, Serialize)]
pub struct RlBenchReport {
    pub env: String,
    pub reward: &'static str,
    pub env_steps: usize,
    pub wall_s: f64,
    /// Env steps per second of wall time, training included (evaluation excluded).
    pub steps_per_s: f64,
    /// Of `wall_s`: acting and stepping the environments.
    pub collect_s: f64,
    /// Of `wall_s`: PPO's gradient epochs.
    pub update_s: f64,
    pub mean_true_return: f32,
    pub eval_episodes: usize,
    pub seed: u64,
    /// The PPO settings used.
    pub ppo: crate::learn::PpoConfig,
}

/// PPO on the environment's true reward, on this thread: rollouts, updates, then the same
/// final evaluation as `bench learn` — a baseline for other RL libraries and for
/// learning from feedback.
pub fn rl(options: RlBenchOptions) -> anyhow::Result<RlBenchReport> {
    use crate::learn::{evaluate, train_on_true_reward, PpoConfig};
    crate::sim::try_make(&options.env)?;
    let settings = parse_settings(&options.overrides).map_err(anyhow::Error::msg)?;
    let mut cfg = PpoConfig::for_env(&options.env)
        .with_settings(&settings)
        .map_err(anyhow::Error::msg)?;
    if let Some(steps) = options.steps {
        ensure!(steps > 0, "--steps must be at least 1");
        cfg.total_timesteps = steps;
    }
    let used = cfg.clone();
    let started = Instant::now();
    let run = train_on_true_reward(&options.env, cfg, options.seed)?;
    let wall_s = started.elapsed().as_secs_f64();
    let (ppo, env_steps) = (run.ppo, run.env_steps);
    let (collect_s, update_s) = (run.collect_s, run.update_s);
    let eval_episodes = ExperimentConfig::default().final_eval_episodes;
    let evaluation = evaluate(
        &options.env,
        &ppo,
        eval_episodes,
        options.seed.wrapping_add(1000),
    )?;
    Ok(RlBenchReport {
        env: options.env,
        reward: "true",
        env_steps,
        wall_s,
        steps_per_s: env_steps as f64 / wall_s.max(1e-9),
        collect_s,
        update_s,
        mean_true_return: evaluation.mean_return,
        eval_episodes,
        seed: options.seed,
        ppo: used,
    })
}

/// What `clicker bench clips` measures.
#[derive(Debug, Clone)]
pub struct ClipBenchOptions {
    pub env: String,
    /// Clip length in seconds of simulated time.
    pub seconds: f32,
    pub width: u32,
    pub height: u32,
    /// How many different clips to render (the figures are medians).
    pub clips: usize,
    pub seed: u64,
}

impl Default for ClipBenchOptions {
    fn default() -> Self {
        ClipBenchOptions {
            env: "cartpole".into(),
            seconds: 1.5,
            width: crate::render::DEFAULT_WIDTH,
            height: crate::render::DEFAULT_HEIGHT,
            clips: 30,
            seed: 0,
        }
    }
}

/// The one JSON line `clicker bench clips` prints.
#[derive(Debug, Clone, Serialize)]
pub struct ClipBenchReport {
    pub env: String,
    pub frames: u32,
    pub width: u32,
    pub height: u32,
    /// Median wall time to draw and encode one player clip (filmstrip PNG), on this thread.
    pub ms_per_clip: f64,
    /// Median size of one player clip.
    pub bytes_per_clip: usize,
    /// 1000 / `ms_per_clip`: clips one core renders per second.
    pub clips_per_s: f64,
    /// Median time and size of the same clip as a GIF (downloads).
    pub gif_ms_per_clip: f64,
    pub gif_bytes_per_clip: usize,
    pub clips: usize,
}

/// Renders `clips` clips of a random policy's feedback rollouts (each from its own seed) and
/// reports medians. The rollouts are made before the clock starts: only drawing and
/// encoding are timed.
pub fn clips(options: ClipBenchOptions) -> anyhow::Result<ClipBenchReport> {
    use rand::SeedableRng;
    let mut env = crate::sim::try_make(&options.env)?;
    ensure!(options.clips > 0, "--clips must be at least 1");
    ensure!(
        options.seconds > 0.0 && options.seconds <= 60.0,
        "--seconds must be in (0, 60]"
    );
    let steps = ((options.seconds * env.fps()).round() as usize).max(1);
    let space = env.action_space();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(options.seed);
    let mut rollouts = Vec::with_capacity(options.clips);
    for i in 0..options.clips {
        env.reset_feedback(options.seed.wrapping_add(i as u64));
        let mut states = Vec::with_capacity(steps);
        for _ in 0..steps {
            let action = space.sample(&mut rng);
            states.push(env.render_state_acting(&action));
            env.step(&action);
        }
        rollouts.push(states);
    }
    let (mut times, mut sizes, mut gif_times, mut gif_sizes) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut frames = 0;
    for states in &rollouts {
        let started = Instant::now();
        let (png, meta) =
            crate::render::render_filmstrip(env.as_ref(), states, options.width, options.height)?;
        times.push(started.elapsed().as_secs_f64() * 1e3);
        sizes.push(png.len());
        frames = meta.frames;
        let started = Instant::now();
        let gif = crate::render::render_gif(env.as_ref(), states, options.width, options.height)?;
        gif_times.push(started.elapsed().as_secs_f64() * 1e3);
        gif_sizes.push(gif.len());
    }
    let ms_per_clip = median_f64(&mut times);
    Ok(ClipBenchReport {
        env: options.env,
        frames,
        width: options.width,
        height: options.height,
        ms_per_clip,
        bytes_per_clip: median_usize(&mut sizes),
        clips_per_s: 1e3 / ms_per_clip.max(1e-9),
        gif_ms_per_clip: median_f64(&mut gif_times),
        gif_bytes_per_clip: median_usize(&mut gif_sizes),
        clips: options.clips,
    })
}

fn median_f64(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values.get(values.len() / 2).copied().unwrap_or(f64::NAN)
}

fn median_usize(values: &mut [usize]) -> usize {
    values.sort_unstable();
    values.get(values.len() / 2).copied().unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn options(feedback: FeedbackMode, evaluative: Option<EvaluativeBench>) -> LearnBenchOptions {
        LearnBenchOptions {
            env: "cartpole".into(),
            labels: 50,
            seed: 0,
            total_timesteps: None,
            ppo: Vec::new(),
            reward: Vec::new(),
            teacher: Teacher::Oracle,
            feedback,
            evaluative,
        }
    }

    fn refusal(feedback: FeedbackMode, settings: EvaluativeBench) -> String {
        match EvaluativePlan::new(&options(feedback, Some(settings))) {
            Ok(plan) => panic!("accepted: {plan:?}"),
            Err(e) => format!("{e:#}"),
        }
    }

    #[test]
    fn evaluative_defaults_to_tamer_at_the_envs_watch_rate_and_both_to_reward_shaping() {
        let plan = EvaluativePlan::new(&options(FeedbackMode::Evaluative, None)).unwrap();
        assert_eq!(plan.rule, Rule::Tamer);
        assert_eq!((plan.run.presses, plan.run.pairs), (50, 0));
        // CartPole's default (`learn::defaults`): 1 frame/s with gamma credit.
        assert_eq!(plan.run.display_fps, 1.0);
        assert_eq!(plan.run.watch_steps, 8);
        assert_eq!(plan.run.eval_episodes, 20);
        assert_eq!(plan.settings.credit, Some(Credit::Gamma));
        let uniform = EvaluativeBench {
            credit: Some(Credit::Uniform),
            watch_fps: Some(50.0),
            ..EvaluativeBench::default()
        };
        let plan = EvaluativePlan::new(&options(FeedbackMode::Evaluative, Some(uniform))).unwrap();
        assert_eq!(plan.run.watch_steps, 400);
        let ev = plan.cfg.evaluative.as_ref().expect("evaluative learner");
        assert_eq!(ev.credit_shape, CreditShape::Uniform);
        let both = EvaluativeBench {
            presses: Some(120),
            credit: Some(Credit::Gamma),
            sabl: true,
            ..EvaluativeBench::default()
        };
        let plan = EvaluativePlan::new(&options(FeedbackMode::Both, Some(both))).unwrap();
        assert_eq!(plan.rule, Rule::RewardShaping);
        assert_eq!((plan.run.presses, plan.run.pairs), (120, 50));
        let ev = plan.cfg.evaluative.expect("evaluative learner");
        assert_eq!(ev.combination, Combination::RewardShaping);
        assert_eq!(ev.silence, SilenceModel::Sabl);
        assert_eq!(
            ev.credit_shape,
            CreditShape::Gamma {
                shape: 2.0,
                scale: 0.28
            }
        );
        // hopper simulates 125 steps/s and shows every 4th: real time is 31.25 frames/s.
        let mut hopper = options(FeedbackMode::Evaluative, None);
        hopper.env = "hopper".into();
        let plan = EvaluativePlan::new(&hopper).unwrap();
        assert_eq!(plan.run.display_fps, 31.25);
        assert_eq!(plan.run.watch_steps, 250);
        assert_eq!(plan.settings.credit, Some(Credit::Uniform));
        // mountaincar: real time (30 fps), gamma credit.
        let mut car = options(FeedbackMode::Evaluative, None);
        car.env = "mountaincar".into();
        let plan = EvaluativePlan::new(&car).unwrap();
        assert_eq!(plan.run.display_fps, 30.0);
        assert_eq!(plan.settings.credit, Some(Credit::Gamma));
    }

    #[test]
    fn contradictory_or_out_of_range_settings_are_refused_with_a_reason() {
        let tamer = EvaluativeBench {
            rule: Some(Rule::Tamer),
            ..EvaluativeBench::default()
        };
        assert!(refusal(FeedbackMode::Both, tamer).contains("--rule tamer"));
        let presses = EvaluativeBench {
            presses: Some(10),
            ..EvaluativeBench::default()
        };
        assert!(refusal(FeedbackMode::Evaluative, presses).contains("--presses"));
        let env_reward = EvaluativeBench {
            env_reward: true,
            ..EvaluativeBench::default()
        };
        assert!(refusal(FeedbackMode::Evaluative, env_reward.clone()).contains("tamer"));
        assert!(refusal(FeedbackMode::Both, env_reward).contains("--env-reward"));
        for fps in [0.0, -1.0, f32::NAN, 1000.0] {
            let bad = EvaluativeBench {
                watch_fps: Some(fps),
                ..EvaluativeBench::default()
            };
            assert!(refusal(FeedbackMode::Evaluative, bad).contains("--watch-fps"));
        }
        let bad = EvaluativeBench {
            beta: -0.5,
            ..EvaluativeBench::default()
        };
        assert!(refusal(FeedbackMode::Evaluative, bad).contains("--beta"));
        let decaying_tamer = EvaluativeBench {
            beta_decay: true,
            ..EvaluativeBench::default()
        };
        assert!(refusal(FeedbackMode::Evaluative, decaying_tamer).contains("--beta-decay"));
        let mut pendulum = options(
            FeedbackMode::Evaluative,
            Some(EvaluativeBench {
                rule: Some(Rule::PolicyShaping),
                ..EvaluativeBench::default()
            }),
        );
        pendulum.env = "pendulum".into();
        let error = format!("{:#}", EvaluativePlan::new(&pendulum).unwrap_err());
        assert!(error.contains("discrete"), "{error}");
        // The rules that only choose actions need a reward for PPO besides the presses.
        let biasing = EvaluativeBench {
            rule: Some(Rule::ActionBiasing),
            ..EvaluativeBench::default()
        };
        assert!(refusal(FeedbackMode::Evaluative, biasing.clone()).contains("--env-reward"));
        let with_env_reward = EvaluativeBench {
            env_reward: true,
            ..biasing
        };
        assert!(
            EvaluativePlan::new(&options(FeedbackMode::Evaluative, Some(with_env_reward))).is_ok()
        );
        let first = EvaluativeBench {
            presses_first: true,
            ..EvaluativeBench::default()
        };
        assert!(refusal(FeedbackMode::Evaluative, first.clone()).contains("--presses-first"));
        assert!(
            EvaluativePlan::new(&options(FeedbackMode::Both, Some(first.clone())))
                .unwrap()
                .run
                .presses_first
        );
        let mut pendulum = options(FeedbackMode::Both, Some(first));
        pendulum.env = "pendulum".into();
        let error = format!("{:#}", EvaluativePlan::new(&pendulum).unwrap_err());
        assert!(
            error.contains("--presses-first") && error.contains("discrete"),
            "{error}"
        );
        assert!(Rule::parse("sharing").is_err() && Credit::parse("beta").is_err());
        for name in Rule::NAMES.split(", ") {
            let rule = Rule::parse(name).unwrap();
            assert_eq!(rule.as_str(), name);
            assert_eq!(rule.combination().name(), name, "a name Combination knows");
        }
        assert_eq!(
            Rule::NAMES.split(", ").collect::<Vec<_>>(),
            Combination::NAMES
        );
        assert_eq!(
            Rule::parse("q_augmentation").unwrap().combination(),
            Combination::QAugmentation
        );
        assert!(parse_feedback("presses").is_err());
    }

    #[test]
    fn the_pairs_line_keeps_its_fields_and_adds_feedback_and_trainer_seconds() {
        let report = LearnBenchReport {
            env: "cartpole".into(),
            feedback: "pairs",
            labels: 100,
            seed: 0,
            mean_true_return: Some(500.0),
            eval_episodes: 20,
            env_steps: 200_000,
            wall_s: 25.0,
            trainer_seconds: 400.0,
            reward_accuracy: Some(0.9),
            evaluative: None,
        };
        let value = serde_json::to_value(&report).unwrap();
        let keys: Vec<&str> = value
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .collect();
        for key in [
            "env",
            "labels",
            "seed",
            "mean_true_return",
            "eval_episodes",
            "env_steps",
            "wall_s",
            "reward_accuracy",
            "feedback",
            "trainer_seconds",
        ] {
            assert!(keys.contains(&key), "{key} missing from {value}");
        }
        assert!(!keys.contains(&"presses"), "{value}");
    }
}
