//! Simulated trainers over HTTP: a teacher that labels through the REST API like a person, reading hidden true rewards as admin.

use crate::learn::Teacher;
use anyhow::{bail, Context};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, Clone)]
pub struct OracleOptions {
    /// Base URL of the server, e.g. `http://127.0.0.1:3000`.
    pub url: String,
    pub admin_token: String,
    pub teacher: Teacher,
    /// Label only this experiment's tasks.
    pub experiment: Option<i64>,
    /// Stop after this many labels.
    pub max_labels: Option<usize>,
    /// Stop after finding no task for this long.
    pub idle_timeout: Option<Duration>,
    /// Pause between answers, to look like a person.
    pub delay: Duration,
    pub seed: u64,
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct OracleReport {
    pub labels: usize,
    pub left: usize,
    pub right: usize,
    pub equal: usize,
    pub cant_tell: usize,
}

struct Client {
    http: reqwest::Client,
    base: String,
    trainer_token: String,
    admin_token: String,
}

impl Client {
    async fn get_json(&self, path: &str, token: &str) -> anyhow::Result<Option<Value>> {
        let response = self
            .http
            .get(format!("{}{path}", self.base))
            .bearer_auth(token)
            .send()
            .await
            .with_context(|| format!("GET {path}"))?;
        match response.status().as_u16() {
            204 => Ok(None),
            200 => Ok(Some(response.json().await?)),
            status => bail!(
                "GET {path} answered {status}: {}",
                response.text().await.unwrap_or_default()
            ),
        }
    }

    async fn true_rewards(&self, segment_id: &Value) -> anyhow::Result<Vec<f32>> {
        let segment = self
            .get_json(&format!("/api/v1/segments/{segment_id}"), &self.admin_token)
            .await?
            .context("segment vanished")?;
        serde_json::from_value(segment["true_rewards"].clone())
            .context("segment without true rewards")
    }
}

/// Labels tasks until `stop` is set, the label limit is reached, or no task came for the idle timeout.
pub async fn run_oracle(
    options: OracleOptions,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<OracleReport> {
    let http = reqwest::Client::builder()
        .timeout(Duration::from_secs(30))
        .build()?;
    let base = options.url.trim_end_matches('/').to_string();
    let created = http
        .post(format!("{base}/api/v1/trainers"))
        .bearer_auth(&options.admin_token)
        .json(&json!({"display_name": format!("oracle ({:?})", options.teacher)}))
        .send()
        .await
        .context("cannot reach the server")?;
    if !created.status().is_success() {
        bail!(
            "creating the oracle's trainer failed ({}): {}",
            created.status(),
            created.text().await.unwrap_or_default()
        );
    }
    let created: Value = created.json().await?;
    let client = Client {
        http,
        base,
        trainer_token: created["token"].as_str().context("no token")?.to_string(),
        admin_token: options.admin_token.clone(),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    let mut report = OracleReport::default();
    let next_path = match options.experiment {
        Some(id) => format!("/api/v1/tasks/next?experiment={id}"),
        None => "/api/v1/tasks/next".to_string(),
    };
    let mut idle_since = Instant::now();
    while !stop.load(Ordering::SeqCst) && options.max_labels.is_none_or(|m| report.labels < m) {
        let Some(task) = client.get_json(&next_path, &client.trainer_token).await? else {
            if options
                .idle_timeout
                .is_some_and(|t| idle_since.elapsed() > t)
            {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
            continue;
        };
        idle_since = Instant::now();
        let clips = task["clips"].as_array().context("task without clips")?;
        if clips.len() != 2 {
            bail!("a pair task must have two clips");
        }
        let left = client.true_rewards(&clips[0]["segment_id"]).await?;
        let right = client.true_rewards(&clips[1]["segment_id"]).await?;
        let choice = options.teacher.choose(&left, &right, &mut rng);
        if !options.delay.is_zero() {
            tokio::time::sleep(options.delay).await;
        }
        let posted = client
            .http
            .post(format!("{}/api/v1/tasks/{}/label", client.base, task["id"]))
            .bearer_auth(&client.trainer_token)
            .json(&json!({"choice": choice.as_str(), "response_ms": options.delay.as_millis() as u64}))
            .send()
            .await?;
        if !posted.status().is_success() {
            bail!(
                "label rejected ({}): {}",
                posted.status(),
                posted.text().await.unwrap_or_default()
            );
        }
        report.labels += 1;
        match choice {
            crate::domain::Choice::Left => report.left += 1,
            crate::domain::Choice::Right => report.right += 1,
            crate::domain::Choice::Equal => report.equal += 1,
            crate::domain::Choice::CantTell => report.cant_tell += 1,
        }
    }
    Ok(report)
}
