//! Benchmarks that print JSON figures: `bench learn` runs the whole loop through HTTP with a simulated teacher.

use crate::app::App;
use crate::config::{Config, ExperimentConfig, Secret};
use crate::http::new_token;
use crate::learn::Teacher;
use crate::oracle::{run_oracle, OracleOptions};
use anyhow::{bail, ensure, Context};
use serde::Serialize;
use serde_json::Value;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, Clone)]
pub struct LearnBenchOptions {
    pub env: String,
    pub labels: usize,
    pub seed: u64,
    /// PPO budget; the environment's default when `None`.
    pub total_timesteps: Option<u64>,
    pub teacher: Teacher,
}

/// The one JSON line `clicker bench learn` prints.
#[derive(Debug, Clone, Serialize)]
pub struct LearnBenchReport {
    pub env: String,
    pub labels: usize,
    pub seed: u64,
    pub mean_true_return: Option<f64>,
    pub eval_episodes: usize,
    pub env_steps: i64,
    pub wall_s: f64,
    pub reward_accuracy: Option<f64>,
}

/// A data directory under the system temp dir, removed on drop.
struct TempDataDir(std::path::PathBuf);

impl Drop for TempDataDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Starts a server on a random port with a fresh database, runs the teacher against it
/// through HTTP until the experiment has its labels and has spent its training budget.
pub async fn learn(options: LearnBenchOptions) -> anyhow::Result<LearnBenchReport> {
    let started = Instant::now();
    crate::sim::try_make(&options.env)?;
    if options.labels == 0 {
        bail!("--labels must be at least 1");
    }
    let dir = TempDataDir(std::env::temp_dir().join(format!("clicker-bench-{}", new_token())));
    let experiment = ExperimentConfig {
        seed: options.seed,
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
        default_env: options.env.clone(),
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
            teacher: options.teacher,
            experiment: Some(1),
            max_labels: Some(options.labels),
            idle_timeout: None,
            delay: Duration::ZERO,
            seed: options.seed,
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
    Ok(LearnBenchReport {
        env: options.env,
        labels: experiment["labels"].as_u64().unwrap_or(0) as usize,
        seed: options.seed,
        mean_true_return: experiment["final_mean_true_return"].as_f64(),
        eval_episodes,
        env_steps: experiment["env_steps"].as_i64().unwrap_or(0),
        wall_s: started.elapsed().as_secs_f64(),
        reward_accuracy: experiment["reward_accuracy"].as_f64(),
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

/// `cfg` with each `name=value` of `overrides` laid on, values parsed as JSON (bare words as
/// strings), so every field of [`PpoConfig`](crate::learn::PpoConfig) can be set by name.
pub fn override_ppo(
    cfg: &crate::learn::PpoConfig,
    overrides: &[String],
) -> anyhow::Result<crate::learn::PpoConfig> {
    let mut value = serde_json::to_value(cfg)?;
    let fields = value
        .as_object_mut()
        .context("PPO settings serialise to an object")?;
    for pair in overrides {
        let (name, raw) = pair
            .split_once('=')
            .with_context(|| format!("{pair:?} is not name=value"))?;
        let name = name.trim();
        ensure!(
            fields.contains_key(name),
            "unknown PPO setting {name:?}; known: {}",
            fields.keys().cloned().collect::<Vec<_>>().join(", ")
        );
        let parsed = serde_json::from_str(raw.trim())
            .unwrap_or_else(|_| Value::String(raw.trim().to_string()));
        fields.insert(name.to_string(), parsed);
    }
    serde_json::from_value(value).context("a PPO setting has a value of the wrong type")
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
    let mut cfg = override_ppo(&PpoConfig::for_env(&options.env), &options.overrides)?;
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
            states.push(env.render_state());
            env.step(&space.sample(&mut rng));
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
