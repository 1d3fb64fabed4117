//! Benchmarks that print JSON figures: `bench learn` runs the whole loop through HTTP with a simulated teacher.

use crate::app::App;
use crate::config::{Config, ExperimentConfig, Secret};
use crate::http::new_token;
use crate::learn::Teacher;
use crate::oracle::{run_oracle, OracleOptions};
use anyhow::{bail, Context};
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
    if crate::sim::make(&options.env).is_none() {
        bail!(
            "unknown environment {:?}; known: {}",
            options.env,
            crate::sim::ENV_IDS.join(", ")
        );
    }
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
