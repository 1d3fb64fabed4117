//! Simulated trainers over HTTP: a teacher that labels pairs or presses good / bad through the REST API like a person, reading hidden data as admin.

use crate::learn::evaluative::{agrees_with, EvaluativeTeacher, SimulatedPress};
use crate::learn::feedback_run::train_expert;
use crate::learn::{Ppo, Teacher};
use anyhow::{bail, Context};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Which kind of trainer the oracle simulates.
#[derive(Debug, Clone, PartialEq)]
pub enum OracleTeacher {
    /// Answers pair tasks (`/api/v1/tasks/next`) from the segments' true returns.
    Pairs(Teacher),
    /// Watches clips (`/api/v1/watch/next`) and presses good / bad by whether the action
    /// on screen is an expert's.
    Evaluative(EvaluativeTeacher),
}

impl OracleTeacher {
    /// A CLI name: `evaluative` (the default [`EvaluativeTeacher`]) or one of
    /// [`Teacher::parse`]'s pair teachers.
    pub fn parse(name: &str) -> Result<OracleTeacher, String> {
        if name == "evaluative" {
            return Ok(OracleTeacher::Evaluative(EvaluativeTeacher::default()));
        }
        Teacher::parse(name).map(OracleTeacher::Pairs).map_err(|_| {
            format!(
                "teacher must be one of oracle, stochastic, myopic, mistake, skip, equal, evaluative; got {name:?}"
            )
        })
    }

    fn display_name(&self) -> String {
        match self {
            OracleTeacher::Pairs(t) => format!("oracle ({t:?})"),
            OracleTeacher::Evaluative(_) => "oracle (evaluative)".to_string(),
        }
    }
}

#[derive(Clone)]
pub struct OracleOptions {
    /// Base URL of the server, e.g. `http://127.0.0.1:3000`.
    pub url: String,
    pub admin_token: String,
    pub teacher: OracleTeacher,
    /// Label only this experiment's tasks (or watch only its clips).
    pub experiment: Option<i64>,
    /// Stop after this many labels (pairs) or presses (evaluative).
    pub max_labels: Option<usize>,
    /// Stop after finding no task or clip for this long.
    pub idle_timeout: Option<Duration>,
    /// Pause between answers, to look like a person.
    pub delay: Duration,
    pub seed: u64,
    /// The evaluative teacher's expert; `None` trains one per environment on its true
    /// reward ([`train_expert`]) before judging. Pair teachers ignore it.
    pub expert: Option<Arc<Ppo>>,
    /// Evaluative: presses the reaction delay pushes past a clip's end land on the next
    /// clip, naming the clip before in `after_clip`, as /watch sends a person's (false:
    /// they are lost).
    pub spill: bool,
    /// Evaluative: watch each clip for as long as it plays (frames / fps), sending the
    /// presses due every second as /watch does, instead of all at once as fast as it can.
    pub real_time: bool,
}

/// How often a real-time evaluative oracle sends its presses and progress, as /watch does.
const REAL_TIME_FLUSH: Duration =
    Duration::from_millis((crate::config::WATCH_REPORT_SECONDS * 1000.0) as u64);

/// What a pair oracle answered.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct PairReport {
    pub labels: usize,
    pub left: usize,
    pub right: usize,
    pub equal: usize,
    pub cant_tell: usize,
}

/// What an evaluative oracle pressed.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct PressReport {
    pub presses: usize,
    pub good: usize,
    pub bad: usize,
    /// Clips watched (each reported with `frames_watched`).
    pub clips: usize,
    /// Times the next clip was not ready when the one before had been watched: with
    /// `real_time`, a wait on screen.
    pub waits: usize,
}

/// The report of either kind of oracle, printed as its JSON object.
#[derive(Debug, Clone, serde::Serialize)]
#[serde(untagged)]
pub enum OracleReport {
    Pairs(PairReport),
    Presses(PressReport),
}

/// How long the oracle keeps retrying a request the server refused for now or did not
/// answer, before it gives up the run.
const RETRY_FOR: Duration = Duration::from_secs(300);

struct Client {
    http: reqwest::Client,
    base: String,
    trainer_token: String,
    admin_token: String,
}

/// What a GET answered: a body, nothing yet (204), the oracle's trainer has met the
/// experiment's quota (204 with `x-clicker-done`: nothing more comes to it), or a conflict
/// (409) with its message.
enum Answer {
    Body(Value),
    /// Nothing yet, with why when the server says (`x-clicker-waiting`: paused, say).
    Nothing(Option<String>),
    QuotaMet,
    Conflict(Refusal),
}

/// A JSON error answer: its code (`closed`: nothing more will come) and message.
struct Refusal {
    code: String,
    message: String,
}

impl Refusal {
    /// The error body as it came; not JSON, the text is the message.
    fn parse(body: &str) -> Refusal {
        let json = serde_json::from_str::<Value>(body).unwrap_or(Value::Null);
        let field = |name: &str| json["error"][name].as_str().map(str::to_string);
        Refusal {
            code: field("code").unwrap_or_default(),
            message: field("message").unwrap_or_else(|| body.to_string()),
        }
    }

    /// The experiment will hand out nothing more of this kind: the run is over.
    fn is_closed(&self) -> bool {
        self.code == "closed"
    }
}

impl Client {
    /// Makes the oracle's trainer account through the admin API.
    async fn sign_up(options: &OracleOptions) -> anyhow::Result<Client> {
        let http = reqwest::Client::builder()
            .timeout(Duration::from_secs(30))
            .build()?;
        let base = options.url.trim_end_matches('/').to_string();
        let created = http
            .post(format!("{base}/api/v1/trainers"))
            .bearer_auth(&options.admin_token)
            .json(&json!({"display_name": options.teacher.display_name()}))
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
        Ok(Client {
            http,
            base,
            trainer_token: created["token"].as_str().context("no token")?.to_string(),
            admin_token: options.admin_token.clone(),
        })
    }

    /// Sends what `request` builds, again while the server says to wait (429, 503 with
    /// their `Retry-After`), fails for a moment (other 5xx) or cannot be reached, backing
    /// off from 0.2 s to 10 s, for up to [`RETRY_FOR`]: a rate limit, a locked database or
    /// a restarting server does not end a run. Anything else is the answer.
    async fn send_retrying(
        &self,
        what: &str,
        request: impl Fn() -> reqwest::RequestBuilder,
    ) -> anyhow::Result<reqwest::Response> {
        let started = Instant::now();
        let mut backoff = Duration::from_millis(200);
        loop {
            let (wait, why) = match request().send().await {
                Ok(response) => {
                    let status = response.status();
                    if !(status.as_u16() == 429 || status.is_server_error()) {
                        return Ok(response);
                    }
                    let asked = response
                        .headers()
                        .get(reqwest::header::RETRY_AFTER)
                        .and_then(|v| v.to_str().ok())
                        .and_then(|v| v.trim().parse::<u64>().ok())
                        .map(Duration::from_secs);
                    (asked.unwrap_or(backoff), format!("answered {status}"))
                }
                Err(e) => (backoff, format!("failed: {e}")),
            };
            if started.elapsed() + wait > RETRY_FOR {
                bail!(
                    "{what} {why}, and still after {} s of retrying",
                    RETRY_FOR.as_secs()
                );
            }
            tracing::warn!(what, why, wait_s = wait.as_secs_f64(), "retrying");
            tokio::time::sleep(wait).await;
            backoff = (backoff * 2).min(Duration::from_secs(10));
        }
    }

    /// POSTs `body` to `path` with the oracle's trainer token (retried as
    /// [`Client::send_retrying`], with `idempotency_key` so a retry is stored once); an
    /// error naming `what` was rejected, with the server's answer, unless it says 2xx.
    async fn post_as_trainer(
        &self,
        path: &str,
        body: &Value,
        what: &str,
        idempotency_key: Option<&str>,
    ) -> anyhow::Result<()> {
        let url = format!("{}{path}", self.base);
        let posted = self
            .send_retrying(what, || {
                let request = self
                    .http
                    .post(&url)
                    .bearer_auth(&self.trainer_token)
                    .json(body);
                match idempotency_key {
                    Some(key) => request.header("Idempotency-Key", key),
                    None => request,
                }
            })
            .await?;
        if !posted.status().is_success() {
            bail!(
                "{what} rejected ({}): {}",
                posted.status(),
                posted.text().await.unwrap_or_default()
            );
        }
        Ok(())
    }

    async fn get(&self, path: &str, token: &str) -> anyhow::Result<Answer> {
        let url = format!("{}{path}", self.base);
        let response = self
            .send_retrying(&format!("GET {path}"), || {
                self.http.get(&url).bearer_auth(token)
            })
            .await?;
        match response.status().as_u16() {
            204 if response.headers().contains_key("x-clicker-done") => Ok(Answer::QuotaMet),
            204 => Ok(Answer::Nothing(
                response
                    .headers()
                    .get("x-clicker-waiting")
                    .and_then(|v| v.to_str().ok())
                    .map(str::to_string),
            )),
            200 => Ok(Answer::Body(response.json().await?)),
            409 => Ok(Answer::Conflict(Refusal::parse(
                &response.text().await.unwrap_or_default(),
            ))),
            status => bail!(
                "GET {path} answered {status}: {}",
                response.text().await.unwrap_or_default()
            ),
        }
    }

    async fn get_json(&self, path: &str, token: &str) -> anyhow::Result<Option<Value>> {
        match self.get(path, token).await? {
            Answer::Body(v) => Ok(Some(v)),
            Answer::Nothing(_) | Answer::QuotaMet => Ok(None),
            Answer::Conflict(refusal) => bail!("GET {path} answered 409: {}", refusal.message),
        }
    }

    async fn segment(&self, segment_id: &Value) -> anyhow::Result<Value> {
        self.get_json(&format!("/api/v1/segments/{segment_id}"), &self.admin_token)
            .await?
            .with_context(|| format!("segment {segment_id} vanished"))
    }

    async fn true_rewards(&self, segment_id: &Value) -> anyhow::Result<Vec<f32>> {
        let segment = self.segment(segment_id).await?;
        if segment["true_rewards"].is_null() {
            bail!(
                "segment {segment_id} has no true rewards to judge it by: a client's upload \
                 carries them only if its meta sends `true_rewards`, one per frame"
            );
        }
        serde_json::from_value(segment["true_rewards"].clone())
            .with_context(|| format!("segment {segment_id}'s true rewards"))
    }
}

/// Labels tasks (or presses on clips) until `stop` is set, the label limit is reached, or
/// nothing came for the idle timeout.
pub async fn run_oracle(
    options: OracleOptions,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<OracleReport> {
    let client = Client::sign_up(&options).await?;
    match &options.teacher {
        OracleTeacher::Pairs(teacher) => run_pairs(&client, &options, teacher, &stop)
            .await
            .map(OracleReport::Pairs),
        OracleTeacher::Evaluative(teacher) => run_presses(&client, &options, teacher, &stop)
            .await
            .map(OracleReport::Presses),
    }
}

async fn run_pairs(
    client: &Client,
    options: &OracleOptions,
    teacher: &Teacher,
    stop: &AtomicBool,
) -> anyhow::Result<PairReport> {
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    let mut report = PairReport::default();
    // A study of presses has no pairs: say which teacher it needs instead of "no more pairs".
    if let Some(id) = options.experiment {
        let row = client
            .get_json(&format!("/api/v1/experiments/{id}"), &client.admin_token)
            .await?
            .with_context(|| format!("there is no experiment {id}"))?;
        if row["config"]["feedback"].as_str() == Some("evaluative") {
            bail!(
                "experiment {id} asks for good / bad presses (feedback \"evaluative\"), not \
                 comparisons of pairs: label it with --teacher evaluative"
            );
        }
    }
    let next_path = match options.experiment {
        Some(id) => format!("/api/v1/tasks/next?experiment={id}"),
        None => "/api/v1/tasks/next".to_string(),
    };
    let mut idle_since = Instant::now();
    let mut waiting_for = None;
    while !stop.load(Ordering::SeqCst) && options.max_labels.is_none_or(|m| report.labels < m) {
        let task = match client.get(&next_path, &client.trainer_token).await? {
            Answer::Body(task) => {
                waiting_for = None;
                task
            }
            Answer::Nothing(why) => {
                say_why_waiting(&mut waiting_for, why);
                if idle_too_long(options.idle_timeout, idle_since) {
                    break;
                }
                tokio::time::sleep(Duration::from_millis(20)).await;
                continue;
            }
            // One simulated trainer: at the experiment's quota none comes to it again.
            Answer::QuotaMet => {
                tracing::info!(
                    labels = report.labels,
                    "the oracle's trainer met the experiment's quota"
                );
                break;
            }
            // No pair will come again (the experiment finished or has all its labels).
            Answer::Conflict(refusal) if refusal.is_closed() => {
                tracing::info!(labels = report.labels, message = %refusal.message, "no more pairs to label");
                break;
            }
            Answer::Conflict(refusal) => bail!("no pairs to label: {}", refusal.message),
        };
        idle_since = Instant::now();
        let clips = task["clips"].as_array().context("task without clips")?;
        if clips.len() != 2 {
            bail!("a pair task must have two clips");
        }
        let left = client.true_rewards(&clips[0]["segment_id"]).await?;
        let right = client.true_rewards(&clips[1]["segment_id"]).await?;
        let choice = teacher.choose(&left, &right, &mut rng);
        if !options.delay.is_zero() {
            tokio::time::sleep(options.delay).await;
        }
        client
            .post_as_trainer(
                &format!("/api/v1/tasks/{}/label", task["id"]),
                &json!({"choice": choice.as_str(), "response_ms": options.delay.as_millis() as u64}),
                "label",
                Some(&format!("oracle-{}", task["id"])),
            )
            .await?;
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

/// The expert of each environment, trained on first use unless one was given.
struct Experts {
    given: Option<Arc<Ppo>>,
    trained: HashMap<String, Arc<Ppo>>,
    /// Environment of each experiment seen.
    envs: HashMap<i64, String>,
    seed: u64,
}

impl Experts {
    async fn for_experiment(
        &mut self,
        client: &Client,
        experiment: i64,
    ) -> anyhow::Result<Arc<Ppo>> {
        let env = match self.envs.get(&experiment) {
            Some(env) => env.clone(),
            None => {
                let row = client
                    .get_json(
                        &format!("/api/v1/experiments/{experiment}"),
                        &client.admin_token,
                    )
                    .await?
                    .with_context(|| format!("experiment {experiment} vanished"))?;
                // Before minutes of training an expert: a study of pairs has no clips to watch.
                let feedback = row["config"]["feedback"].as_str().unwrap_or("pairs");
                if feedback == "pairs" {
                    bail!(
                        "experiment {experiment} asks for comparisons of pairs (feedback \"pairs\"), \
                         not presses: label it with --teacher oracle (or another pair teacher)"
                    );
                }
                let env = row["env"]
                    .as_str()
                    .with_context(|| format!("experiment {experiment} names no env"))?
                    .to_string();
                self.envs.insert(experiment, env.clone());
                env
            }
        };
        if let Some(expert) = &self.given {
            return Ok(expert.clone());
        }
        if let Some(expert) = self.trained.get(&env) {
            return Ok(expert.clone());
        }
        crate::sim::try_make(&env).with_context(|| {
            format!("experiment {experiment}'s env has no built-in expert to judge against")
        })?;
        tracing::info!(env = %env, "training the evaluative oracle's expert on the true reward");
        let started = Instant::now();
        let (id, seed) = (env.clone(), self.seed);
        let expert = tokio::task::spawn_blocking(move || train_expert(&id, seed))
            .await
            .context("training the expert panicked")?
            .with_context(|| format!("training an expert for {env}"))?;
        tracing::info!(
            env = %env,
            seconds = started.elapsed().as_secs_f64(),
            "trained the evaluative oracle's expert"
        );
        let expert = Arc::new(expert);
        self.trained.insert(env, expert.clone());
        Ok(expert)
    }
}

/// The shown step of each frame of a watch clip: observation and stored action.
struct ClipSteps {
    observations: Vec<Vec<f32>>,
    actions: Vec<Vec<f32>>,
    steps_per_frame: usize,
}

impl ClipSteps {
    /// The (observation, action) on screen at `frame`: step `frame × steps_per_frame` of the
    /// clip's segments played back to back (the last step past the end).
    fn at(&self, frame: usize) -> Option<(&[f32], &[f32])> {
        let last = self
            .observations
            .len()
            .min(self.actions.len())
            .checked_sub(1)?;
        let step = frame.saturating_mul(self.steps_per_frame).min(last);
        Some((&self.observations[step], &self.actions[step]))
    }
}

async fn clip_steps(client: &Client, clip: &Value) -> anyhow::Result<ClipSteps> {
    let mut segments: Vec<&Value> = clip["segments"]
        .as_array()
        .context("watch clip without segments")?
        .iter()
        .collect();
    segments.sort_by_key(|s| s["first_frame"].as_u64().unwrap_or(0));
    let (mut observations, mut actions) = (Vec::new(), Vec::new());
    for s in segments {
        let id = &s["segment_id"];
        let data = client.segment(id).await?;
        let obs: Vec<Vec<f32>> = serde_json::from_value(data["observations"].clone())
            .with_context(|| format!("segment {id} without observations"))?;
        let acts: Vec<Vec<f32>> = serde_json::from_value(data["actions"].clone())
            .with_context(|| format!("segment {id} without actions"))?;
        if obs.len() != acts.len() {
            bail!(
                "segment {id} has {} observations but {} actions",
                obs.len(),
                acts.len()
            );
        }
        observations.extend(obs);
        actions.extend(acts);
    }
    Ok(ClipSteps {
        observations,
        actions,
        steps_per_frame: clip["steps_per_frame"].as_u64().unwrap_or(1).max(1) as usize,
    })
}

/// The words a +1 and a −1 press stand for: the highest-valued positive word and the
/// lowest-valued negative one.
fn press_words(vocabulary: &Value) -> Words {
    let words: Vec<(String, f64)> = vocabulary
        .as_array()
        .map(|ws| {
            ws.iter()
                .filter_map(|w| Some((w["word"].as_str()?.to_string(), w["value"].as_f64()?)))
                .collect()
        })
        .unwrap_or_default();
    let good = words
        .iter()
        .filter(|(_, v)| *v > 0.0)
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(w, _)| w.clone());
    let bad = words
        .iter()
        .filter(|(_, v)| *v < 0.0)
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(w, _)| w.clone());
    (good, bad)
}

fn unix_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

/// Whether a 409 from `watch/next` ends the run (the experiment finished, failed, or has
/// all its presses: code `closed`), is a pause to wait out, or is an error to report.
async fn conflict_ends_run(
    client: &Client,
    experiment: Option<i64>,
    refusal: &Refusal,
) -> anyhow::Result<bool> {
    if refusal.is_closed() {
        tracing::info!(message = %refusal.message, "no more clips to watch");
        return Ok(true);
    }
    if let Some(id) = experiment {
        if let Some(row) = client
            .get_json(&format!("/api/v1/experiments/{id}"), &client.admin_token)
            .await?
        {
            if row["status"] == "paused" {
                return Ok(false);
            }
        }
    }
    bail!("no clips to watch: {}", refusal.message)
}

async fn run_presses(
    client: &Client,
    options: &OracleOptions,
    teacher: &EvaluativeTeacher,
    stop: &AtomicBool,
) -> anyhow::Result<PressReport> {
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    let mut report = PressReport::default();
    let mut experts = Experts {
        given: options.expert.clone(),
        trained: HashMap::new(),
        envs: HashMap::new(),
        seed: options.seed,
    };
    if let Some(id) = options.experiment {
        // Train before the first clip, so its presses do not wait on it.
        experts.for_experiment(client, id).await?;
    }
    let next_path = match options.experiment {
        Some(id) => format!("/api/v1/watch/next?experiment={id}"),
        None => "/api/v1/watch/next".to_string(),
    };
    let mut idle_since = Instant::now();
    // With `spill`: the clip watched last, and its presses that came after its end.
    let (mut previous, mut carried) = (None::<i64>, Vec::<SimulatedPress>::new());
    // Between a clip watched and the next one handed out.
    let mut waiting = false;
    let mut waiting_for = None;
    while !stop.load(Ordering::SeqCst) && options.max_labels.is_none_or(|m| report.presses < m) {
        let clip = match client.get(&next_path, &client.trainer_token).await? {
            Answer::Body(clip) => {
                waiting = false;
                waiting_for = None;
                clip
            }
            Answer::Nothing(why) => {
                say_why_waiting(&mut waiting_for, why);
                if idle_too_long(options.idle_timeout, idle_since) {
                    break;
                }
                if report.clips > 0 && !waiting {
                    report.waits += 1;
                }
                waiting = true;
                // In real time a wait between clips means the next one does not follow on
                // screen; at full speed no time passes for the simulated trainer.
                if options.real_time {
                    (previous, carried) = (None, Vec::new());
                }
                tokio::time::sleep(Duration::from_millis(200)).await;
                continue;
            }
            Answer::QuotaMet => {
                tracing::info!(
                    presses = report.presses,
                    "the oracle's trainer watched the experiment's watch quota"
                );
                break;
            }
            Answer::Conflict(refusal) => {
                (previous, carried) = (None, Vec::new());
                if conflict_ends_run(client, options.experiment, &refusal).await? {
                    break;
                }
                if idle_too_long(options.idle_timeout, idle_since) {
                    break;
                }
                tokio::time::sleep(Duration::from_millis(200)).await;
                continue;
            }
        };
        idle_since = Instant::now();
        let clip_id = clip["clip_id"].as_i64().context("watch clip without id")?;
        // Like /watch, say at once that the clip is on screen: the worker makes the next
        // one while this one is judged.
        post_presses(client, clip_id, Vec::new(), 0).await?;
        let experiment = clip["experiment_id"]
            .as_i64()
            .context("watch clip without experiment")?;
        let frames = clip["frames"]
            .as_u64()
            .context("watch clip without frames")? as usize;
        let fps = clip["fps"]
            .as_f64()
            .filter(|f| f.is_finite() && *f > 0.0)
            .context("watch clip without a positive fps")?;
        let expert = experts.for_experiment(client, experiment).await?;
        let steps = clip_steps(client, &clip).await?;
        let space = expert.action_space().clone();
        // (press, the clip shown before it): late presses of the clip before come first.
        let before = previous.replace(clip_id);
        let mut presses: Vec<(SimulatedPress, Option<i64>)> = teacher
            .watch_next(
                frames,
                fps as f32,
                |frame| match steps.at(frame) {
                    Some((obs, action)) => expert
                        .greedy_action(obs)
                        .is_ok_and(|best| agrees_with(&space, action, &best)),
                    None => false,
                },
                &mut carried,
                options.spill,
                &mut rng,
            )
            .into_iter()
            .map(|(p, late)| (p, before.filter(|_| late)))
            .collect();
        let words = press_words(&clip["vocabulary"]);
        // A press whose sign the vocabulary has no word for is silence.
        presses.retain(|(p, _)| {
            if p.value > 0.0 {
                words.0.is_some()
            } else {
                words.1.is_some()
            }
        });
        let mut watched = frames;
        if let Some(max) = options.max_labels {
            let left = max - report.presses;
            if presses.len() > left {
                presses.truncate(left);
                // Stopped watching right after the last press.
                watched = presses.last().map_or(0, |(p, _)| p.frame + 1);
            }
        }
        if !options.delay.is_zero() {
            tokio::time::sleep(options.delay).await;
        }
        let sent = if options.real_time {
            watch_in_real_time(client, clip_id, fps, &words, &presses, watched, stop).await?
        } else {
            let now = unix_ms();
            let body = press_bodies(clip_id, fps, &words, &presses, 0, |_| now);
            post_presses(client, clip_id, body, watched).await?;
            presses.len()
        };
        let presses = &presses[..sent];
        report.clips += 1;
        report.presses += presses.len();
        report.good += presses.iter().filter(|(p, _)| p.value > 0.0).count();
        report.bad += presses.iter().filter(|(p, _)| p.value <= 0.0).count();
    }
    Ok(report)
}

/// Plays a clip of `watched` frames at `fps` in real time: every [`REAL_TIME_FLUSH`] it
/// sends the presses whose frame has come on screen (stamped with the wall-clock time of
/// that frame) and how far it has watched, and it returns when the clip has played out
/// (or `stop` is set), with how many presses it sent.
async fn watch_in_real_time(
    client: &Client,
    clip_id: i64,
    fps: f64,
    words: &Words,
    presses: &[(SimulatedPress, Option<i64>)],
    watched: usize,
    stop: &AtomicBool,
) -> anyhow::Result<usize> {
    let started = Instant::now();
    let started_ms = unix_ms();
    let frame_ms = |frame: usize| started_ms + (frame as f64 * 1000.0 / fps).round() as i64;
    let clip_end = Duration::from_secs_f64(watched as f64 / fps);
    let (mut sent, mut reported) = (0, 0);
    loop {
        let elapsed = started.elapsed();
        // Frames that have come on screen so far (all of them once the clip has played).
        let on_screen = if elapsed >= clip_end {
            watched
        } else {
            ((elapsed.as_secs_f64() * fps).floor() as usize).min(watched)
        };
        let due = presses[sent..]
            .iter()
            .take_while(|(p, _)| p.frame < on_screen)
            .count();
        // Like /watch, say how far it has played every tick, presses or not: the worker
        // makes the next clip as this one nears its end.
        if due > 0 || on_screen > reported {
            let body = press_bodies(clip_id, fps, words, &presses[sent..sent + due], sent, |p| {
                frame_ms(p.frame)
            });
            post_presses(client, clip_id, body, on_screen).await?;
            (sent, reported) = (sent + due, on_screen);
        }
        if on_screen == watched || stop.load(Ordering::SeqCst) {
            return Ok(sent);
        }
        let next_tick = (elapsed + REAL_TIME_FLUSH).min(clip_end);
        tokio::time::sleep_until((started + next_tick).into()).await;
    }
}

/// The vocabulary's words for a good and a bad press (`None`: it has none of that sign).
type Words = (Option<String>, Option<String>);

/// The JSON of presses on one clip, ids numbered from `first` within the clip, each
/// stamped with the wall-clock time `at_ms` gives it.
fn press_bodies(
    clip_id: i64,
    fps: f64,
    (good_word, bad_word): &Words,
    presses: &[(SimulatedPress, Option<i64>)],
    first: usize,
    at_ms: impl Fn(&SimulatedPress) -> i64,
) -> Vec<Value> {
    presses
        .iter()
        .enumerate()
        .map(|(i, (p, after_clip))| {
            let word = if p.value > 0.0 { good_word } else { bad_word };
            let mut press = json!({
                "id": format!("oracle-{clip_id}-{}", first + i),
                "frame": p.frame,
                "word": word,
                "at_ms": at_ms(p),
                "display_fps": fps,
            });
            if let Some(before) = after_clip {
                press["after_clip"] = json!(before);
            }
            press
        })
        .collect()
}

/// Sends one batch of presses on a clip and how far it was watched.
async fn post_presses(
    client: &Client,
    clip_id: i64,
    presses: Vec<Value>,
    frames_watched: usize,
) -> anyhow::Result<()> {
    client
        .post_as_trainer(
            &format!("/api/v1/watch/{clip_id}/presses"),
            &json!({"presses": presses, "frames_watched": frames_watched}),
            &format!("presses on clip {clip_id}"),
            // Each press has an id of its own: a batch sent again stores nothing twice.
            None,
        )
        .await
}

/// Logs the server's reason for handing out nothing (the experiment is paused, say) once
/// each time it changes, so a run that waits says what it waits for.
fn say_why_waiting(said: &mut Option<String>, why: Option<String>) {
    if let Some(why) = why {
        if said.as_deref() != Some(why.as_str()) {
            tracing::info!("waiting: {why}");
            *said = Some(why);
        }
    }
}

/// No task or clip has come for longer than the oracle's idle timeout (never without one).
fn idle_too_long(timeout: Option<Duration>, idle_since: Instant) -> bool {
    timeout.is_some_and(|t| idle_since.elapsed() > t)
}
