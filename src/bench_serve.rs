//! The load benchmark: a real server training the default experiment, N simulated trainers over loopback HTTP labelling pairs or pressing good / bad on /watch clips, and a count of everything acknowledged.

use crate::app::App;
use crate::bench::TempDataDir;
use crate::config::{Config, ExperimentConfig, FeedbackMode, Secret};
use crate::domain::{ExperimentId, SegmentId};
use crate::http::{hash_token, new_token};
use crate::store::{ModelKind, Role, Store};
use anyhow::{bail, ensure, Context};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::collections::HashSet;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// What `clicker bench serve` runs.
#[derive(Debug, Clone)]
pub struct ServeBenchOptions {
    pub trainers: usize,
    pub seconds: f64,
    pub env: String,
    pub seed: u64,
    /// Labels (with presses: batches) per second all trainers together aim at, each paced
    /// at `rate / trainers`; `None`: closed loop, every trainer asks again the moment it is
    /// answered.
    pub rate: Option<f64>,
    /// `Pairs`: next task, label, repeat. `Evaluative`: the default experiment takes
    /// presses, and every trainer watches clips and posts batches of presses on them.
    pub feedback: FeedbackMode,
    /// Evaluative: the default experiment's `watch_quota_seconds`, so every press batch and
    /// clip request also counts the trainer's time watched (set it above what a run
    /// watches, e.g. 86400, to measure that cost alone).
    pub watch_quota_seconds: Option<f64>,
}

/// One JSON line: throughput, latency of every trainer request, and what went wrong.
#[derive(Debug, Serialize)]
pub struct ServeBenchReport {
    /// "pairs" or "evaluative".
    pub feedback: &'static str,
    /// `--watch-quota-seconds`: the default experiment's watch quota; null for none.
    pub watch_quota_seconds: Option<f64>,
    pub trainers: usize,
    pub seconds: f64,
    /// `--rate`: the labels per second offered; null for the closed loop.
    pub offered_labels_per_s: Option<f64>,
    /// Labels the server acknowledged (201) during the run.
    pub labels: usize,
    pub labels_per_s: f64,
    /// With presses: presses acknowledged (counted from the answers' `accepted`), per
    /// second, and the p99 latency of the batch posts alone.
    pub presses: usize,
    pub presses_per_s: f64,
    pub press_batch_p99_ms: f64,
    /// Latency of every request (next task or clip, label or batch), in milliseconds.
    pub p50_ms: f64,
    pub p99_ms: f64,
    /// Of label posts alone.
    pub label_p99_ms: f64,
    /// Answers other than 2xx, and requests that got no answer.
    pub errors: usize,
    /// Acknowledged labels (or presses) missing from the database at the end.
    pub lost: usize,
    /// `next` answered 204: nothing to label (or no unwatched clip) at that moment.
    pub no_task: usize,
    pub requests: usize,
    /// The worker was training throughout: its experiment's status and the reward-model
    /// versions it stored during the run.
    pub worker_status: String,
    pub reward_refits: i64,
    /// Ĥ versions stored during the run (with presses).
    pub h_refits: i64,
    /// Tasks still open when the trainers stopped (the feeder keeps `4 × trainers`).
    pub open_tasks_at_end: i64,
    /// Labels and leases the writer wrote per transaction (per fsync) during the run.
    pub writes_per_commit: f64,
    /// Peak resident memory of the process (server, worker and clients), in MB.
    pub peak_rss_mb: Option<f64>,
}

/// Open tasks kept queued per trainer, so trainers never run dry for want of pairs.
const OPEN_TASKS_PER_TRAINER: i64 = 4;
/// Segments the worker must have stored before the trainers start.
const MIN_SEGMENTS: usize = 4;

/// Starts the server with the default experiment training, waits for its first segments,
/// then drives the trainers for `seconds` and counts.
pub async fn serve(options: ServeBenchOptions) -> anyhow::Result<ServeBenchReport> {
    ensure!(options.trainers > 0, "--trainers must be at least 1");
    ensure!(
        options.seconds > 0.0 && options.seconds <= 3600.0,
        "--seconds must be in (0, 3600]"
    );
    if let Some(rate) = options.rate {
        ensure!(
            rate.is_finite() && (0.001..=1_000_000.0).contains(&rate),
            "--rate must be 0.001-1000000 labels per second"
        );
    }
    ensure!(
        options.feedback != FeedbackMode::Both,
        "--feedback must be pairs or evaluative: a run drives one kind of trainer"
    );
    let presses = options.feedback == FeedbackMode::Evaluative;
    ensure!(
        presses || options.watch_quota_seconds.is_none(),
        "--watch-quota-seconds counts time watched on /watch: it needs --feedback evaluative"
    );
    // One trainer's time from one label to the next when paced.
    let cycle = options
        .rate
        .map(|rate| Duration::from_secs_f64(options.trainers as f64 / rate));
    crate::sim::try_make(&options.env)?;
    let dir = TempDataDir(std::env::temp_dir().join(format!("clicker-serve-{}", new_token())));
    let config = Config {
        bind: "127.0.0.1:0".parse()?,
        data_dir: dir.0.clone(),
        admin_token: Some(Secret::new(new_token())),
        // A simulated trainer with no pause asks far faster than a person (past 100
        // requests/s with few trainers): the per-trainer limit stays on, so its cost is
        // measured, but set above what the loop can reach, so it refuses nothing.
        trainer_requests_per_s: 1_000_000,
        trainer_burst: 1_000_000,
        // Every simulated trainer connects from this machine's address.
        max_connections_per_ip: 100_000,
        default_env: Some(options.env.clone()),
        default_experiment: ExperimentConfig {
            seed: options.seed,
            // Labels arrive far faster than a crowd gives them: the worker keeps learning
            // from them for the whole run instead of finishing early.
            total_labels: None,
            total_timesteps: Some(crate::config::MAX_TOTAL_TIMESTEPS),
            feedback: options.feedback,
            watch_quota_seconds: options.watch_quota_seconds,
            ..ExperimentConfig::default()
        },
        ..Config::default()
    };
    let app = App::start(config).await?;
    let experiment = ExperimentId(1);
    let store = app.state.store.clone();
    if presses {
        wait_for_watch_clip(&store, experiment).await?;
    } else {
        wait_for_segments(&store, experiment).await?;
    }
    let reward_before = latest_version(&store, experiment, ModelKind::Reward).await?;
    let h_before = latest_version(&store, experiment, ModelKind::Feedback).await?;

    let mut tokens = Vec::with_capacity(options.trainers);
    for i in 0..options.trainers {
        let token = new_token();
        store
            .create_trainer(&format!("load-{i}"), Role::Trainer, &hash_token(&token))
            .await?;
        tokens.push(token);
    }
    let stop = Arc::new(AtomicBool::new(false));
    // Presses need no task queue: the worker keeps clips ready, and a trainer who has
    // watched them all replays the last one, as the watch page does.
    let target = if presses {
        0
    } else {
        options.trainers as i64 * OPEN_TASKS_PER_TRAINER
    };
    let feeder = tokio::spawn(feed_tasks(
        store.clone(),
        experiment,
        target,
        options.seed,
        stop.clone(),
    ));
    // Let the feeder fill the queue before the clock starts.
    while store.count_open_tasks(experiment).await? < target / 2 {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }

    let addr = app.addr;
    let writes_before = store.writer_stats();
    let started = Instant::now();
    let deadline = started + Duration::from_secs_f64(options.seconds);
    let mut trainers = Vec::with_capacity(options.trainers);
    for (i, token) in tokens.into_iter().enumerate() {
        // Paced trainers start spread over one cycle, not all at once.
        let pace = cycle.map(|cycle| Pace {
            cycle,
            first: started + cycle.mul_f64(i as f64 / options.trainers as f64),
        });
        trainers.push(if presses {
            tokio::spawn(run_watcher(addr, token, i, deadline, pace))
        } else {
            tokio::spawn(run_trainer(addr, token, i, deadline, pace))
        });
    }
    let mut tally = Tally::default();
    for trainer in trainers {
        tally.merge(trainer.await.context("a simulated trainer panicked")?);
    }
    let elapsed = started.elapsed().as_secs_f64();
    let open_tasks_at_end = store.count_open_tasks(experiment).await?;
    let writes = store.writer_stats();
    let writes_per_commit = (writes.jobs - writes_before.jobs) as f64
        / (writes.commits - writes_before.commits).max(1) as f64;
    stop.store(true, Ordering::SeqCst);
    feeder.await.context("the task feeder panicked")??;

    let stored: HashSet<i64> = store.label_ids(experiment).await?.into_iter().collect();
    // Press receipts carry counts, not ids: every press has an id of its own, so fewer rows
    // than acknowledged presses means some were lost.
    let stored_presses = store.count_presses(experiment).await?.max(0) as usize;
    let lost = tally.acked.iter().filter(|id| !stored.contains(id)).count()
        + tally.pressed.saturating_sub(stored_presses);
    let status = store
        .experiment(experiment)
        .await?
        .map(|e| e.status.as_str().to_string())
        .unwrap_or_else(|| "missing".into());
    let reward_refits =
        latest_version(&store, experiment, ModelKind::Reward).await? - reward_before;
    let h_refits = latest_version(&store, experiment, ModelKind::Feedback).await? - h_before;
    app.shutdown().await?;

    let mut all = tally.latencies_us.clone();
    all.extend_from_slice(&tally.label_latencies_us);
    all.extend_from_slice(&tally.batch_latencies_us);
    Ok(ServeBenchReport {
        feedback: options.feedback.as_str(),
        watch_quota_seconds: options.watch_quota_seconds,
        trainers: options.trainers,
        seconds: round3(elapsed),
        offered_labels_per_s: options.rate,
        labels: tally.acked.len(),
        labels_per_s: round1(tally.acked.len() as f64 / elapsed),
        presses: tally.pressed,
        presses_per_s: round1(tally.pressed as f64 / elapsed),
        press_batch_p99_ms: percentile_ms(&mut tally.batch_latencies_us, 0.99),
        p50_ms: percentile_ms(&mut all, 0.50),
        p99_ms: percentile_ms(&mut all, 0.99),
        label_p99_ms: percentile_ms(&mut tally.label_latencies_us, 0.99),
        errors: tally.errors,
        lost,
        no_task: tally.no_task,
        requests: all.len(),
        worker_status: status,
        reward_refits,
        h_refits,
        open_tasks_at_end,
        writes_per_commit: round1(writes_per_commit),
        peak_rss_mb: peak_rss_mb(),
    })
}

async fn wait_for_segments(store: &Store, experiment: ExperimentId) -> anyhow::Result<()> {
    let since = Instant::now();
    loop {
        let n = store
            .segment_ids(experiment, MIN_SEGMENTS as i64)
            .await?
            .len();
        if n >= MIN_SEGMENTS {
            return Ok(());
        }
        if since.elapsed() > Duration::from_secs(120) {
            bail!("the worker stored only {n} segments in 120 s; is the experiment running?");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn wait_for_watch_clip(store: &Store, experiment: ExperimentId) -> anyhow::Result<()> {
    let since = Instant::now();
    while store.count_watch_clips(experiment).await? == 0 {
        if since.elapsed() > Duration::from_secs(120) {
            bail!("the worker made no watch clip in 120 s; is the experiment running?");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    Ok(())
}

async fn latest_version(
    store: &Store,
    experiment: ExperimentId,
    kind: ModelKind,
) -> anyhow::Result<i64> {
    Ok(store
        .latest_model(experiment, kind)
        .await?
        .map(|m| m.version)
        .unwrap_or(0))
}

/// Keeps `target` open tasks queued: random pairs of the experiment's newest segments (the
/// worker's own queue is sized for people, a few pairs ahead).
async fn feed_tasks(
    store: Store,
    experiment: ExperimentId,
    target: i64,
    seed: u64,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<()> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut segments: Vec<SegmentId> = Vec::new();
    let mut refreshed = Instant::now() - Duration::from_secs(60);
    while !stop.load(Ordering::SeqCst) {
        if refreshed.elapsed() > Duration::from_secs(2) {
            segments = store.segment_ids(experiment, 256).await?;
            refreshed = Instant::now();
        }
        let open = store.count_open_tasks(experiment).await?;
        if open < target && segments.len() >= 2 {
            let pairs: Vec<(SegmentId, SegmentId)> = (0..(target - open).min(2000))
                .map(|_| {
                    let a = rng.gen_range(0..segments.len());
                    let mut b = rng.gen_range(0..segments.len() - 1);
                    if b >= a {
                        b += 1;
                    }
                    (segments[a], segments[b])
                })
                .collect();
            store.insert_pair_tasks(experiment, &pairs, 1).await?;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    Ok(())
}

#[derive(Default)]
struct Tally {
    acked: Vec<i64>,
    /// Presses the server said it stored.
    pressed: usize,
    latencies_us: Vec<u32>,
    label_latencies_us: Vec<u32>,
    batch_latencies_us: Vec<u32>,
    errors: usize,
    no_task: usize,
}

impl Tally {
    fn merge(&mut self, other: Tally) {
        self.acked.extend(other.acked);
        self.pressed += other.pressed;
        self.latencies_us.extend(other.latencies_us);
        self.label_latencies_us.extend(other.label_latencies_us);
        self.batch_latencies_us.extend(other.batch_latencies_us);
        self.errors += other.errors;
        self.no_task += other.no_task;
    }
}

#[derive(Deserialize)]
struct TaskId {
    id: i64,
}

#[derive(Deserialize)]
struct Receipt {
    label_id: i64,
}

const CHOICES: [&str; 4] = ["left", "right", "equal", "cant_tell"];

/// One trainer's HTTP/1.1 connection to the server: one request at a time, kept alive.
///
/// A plain hyper connection rather than reqwest's pooled client: the clients share the
/// server's two cores, and every cycle a client spends is one the server does not get.
struct Connection {
    sender: hyper::client::conn::http1::SendRequest<http_body_util::Full<axum::body::Bytes>>,
    host: String,
    bearer: String,
}

impl Connection {
    async fn open(addr: std::net::SocketAddr, token: &str) -> anyhow::Result<Connection> {
        let stream = tokio::net::TcpStream::connect(addr).await?;
        stream.set_nodelay(true)?;
        let (sender, conn) =
            hyper::client::conn::http1::handshake(hyper_util::rt::TokioIo::new(stream)).await?;
        tokio::spawn(conn);
        Ok(Connection {
            sender,
            host: addr.to_string(),
            bearer: format!("Bearer {token}"),
        })
    }

    /// Sends one request and reads the whole answer: its status and body.
    async fn send(
        &mut self,
        method: axum::http::Method,
        path: &str,
        idempotency_key: Option<String>,
        body: Option<String>,
    ) -> anyhow::Result<(axum::http::StatusCode, axum::body::Bytes)> {
        use axum::http::header;
        use http_body_util::BodyExt;
        let mut request = axum::http::Request::builder()
            .method(method)
            .uri(path)
            .header(header::HOST, &self.host)
            .header(header::AUTHORIZATION, &self.bearer);
        if let Some(key) = idempotency_key {
            request = request.header("idempotency-key", key);
        }
        if body.is_some() {
            request = request.header(header::CONTENT_TYPE, "application/json");
        }
        let request = request.body(http_body_util::Full::new(axum::body::Bytes::from(
            body.unwrap_or_default(),
        )))?;
        self.sender.ready().await?;
        let answer = self.sender.send_request(request).await?;
        let status = answer.status();
        let body = answer.into_body().collect().await?.to_bytes();
        Ok((status, body))
    }
}

/// When a paced trainer starts each label: at `first`, then every `cycle`, or at once when
/// the last one ran late (a late trainer does not catch up in a burst).
#[derive(Clone, Copy)]
struct Pace {
    cycle: Duration,
    first: Instant,
}

/// One simulated trainer's turns: its pace, its deadline and its kept-alive connection.
struct Turns {
    addr: std::net::SocketAddr,
    token: String,
    deadline: Instant,
    pace: Option<Pace>,
    due: Option<Instant>,
    connection: Option<Connection>,
}

enum Turn {
    Go,
    /// No connection could be opened: try again.
    Retry,
    /// The deadline has passed.
    Stop,
}

impl Turns {
    fn new(
        addr: std::net::SocketAddr,
        token: String,
        deadline: Instant,
        pace: Option<Pace>,
    ) -> Turns {
        Turns {
            addr,
            token,
            deadline,
            pace,
            due: pace.map(|p| p.first),
            connection: None,
        }
    }

    /// Waits for the trainer's next turn (paced, or at once) and opens a connection if the
    /// last one broke.
    async fn next(&mut self, tally: &mut Tally) -> Turn {
        if let (Some(at), Some(pace)) = (self.due, self.pace) {
            tokio::time::sleep_until(at.into()).await;
            self.due = Some((at + pace.cycle).max(Instant::now()));
        }
        if Instant::now() >= self.deadline {
            return Turn::Stop;
        }
        if self.connection.is_none() {
            match Connection::open(self.addr, &self.token).await {
                Ok(conn) => self.connection = Some(conn),
                Err(_) => {
                    tally.errors += 1;
                    tokio::time::sleep(Duration::from_millis(5)).await;
                    return Turn::Retry;
                }
            }
        }
        Turn::Go
    }

    /// Sends one request; a connection that fails is dropped, and the next turn opens
    /// another.
    async fn send(
        &mut self,
        method: axum::http::Method,
        path: &str,
        idempotency_key: Option<String>,
        body: Option<String>,
    ) -> anyhow::Result<(axum::http::StatusCode, axum::body::Bytes)> {
        let conn = self.connection.as_mut().context("no connection")?;
        let answer = conn.send(method, path, idempotency_key, body).await;
        if answer.is_err() {
            self.connection = None;
        }
        answer
    }
}

/// One trainer: next task, label it, repeat until the deadline. Every answer is timed.
async fn run_trainer(
    addr: std::net::SocketAddr,
    token: String,
    index: usize,
    deadline: Instant,
    pace: Option<Pace>,
) -> Tally {
    let mut tally = Tally::default();
    let mut sequence = 0u64;
    let mut turns = Turns::new(addr, token, deadline, pace);
    loop {
        match turns.next(&mut tally).await {
            Turn::Stop => break,
            Turn::Retry => continue,
            Turn::Go => {}
        }
        let sent = Instant::now();
        let answer = turns
            .send(
                axum::http::Method::GET,
                "/api/v1/tasks/next?experiment=1",
                None,
                None,
            )
            .await;
        tally.latencies_us.push(micros(sent));
        let task = match answer {
            Ok((axum::http::StatusCode::NO_CONTENT, _)) => {
                tally.no_task += 1;
                tokio::time::sleep(Duration::from_millis(5)).await;
                continue;
            }
            Ok((axum::http::StatusCode::OK, body)) => serde_json::from_slice::<TaskId>(&body).ok(),
            // A broken connection (the next turn opens a new one) or another answer.
            Ok(_) | Err(_) => None,
        };
        let Some(task) = task else {
            tally.errors += 1;
            continue;
        };
        sequence += 1;
        let body = serde_json::json!({
            "choice": CHOICES[(sequence as usize + index) % CHOICES.len()],
            "response_ms": 1500,
        })
        .to_string();
        let sent = Instant::now();
        let answer = turns
            .send(
                axum::http::Method::POST,
                &format!("/api/v1/tasks/{}/label", task.id),
                Some(format!("load-{index}-{sequence}")),
                Some(body),
            )
            .await;
        tally.label_latencies_us.push(micros(sent));
        let receipt = match answer {
            Ok((axum::http::StatusCode::CREATED, body)) => {
                serde_json::from_slice::<Receipt>(&body).ok()
            }
            Ok(_) | Err(_) => None,
        };
        match receipt {
            Some(receipt) => tally.acked.push(receipt.label_id),
            None => tally.errors += 1,
        }
    }
    tally
}

#[derive(Deserialize)]
struct WatchClip {
    clip_id: i64,
    frames: i64,
    fps: f64,
}

#[derive(Deserialize)]
struct PressReceipt {
    accepted: usize,
    duplicates: usize,
}

/// Presses in one batch: the watch page sends what was pressed since its last send, about
/// once a second; a few presses a second is a busy trainer.
const PRESSES_PER_BATCH: usize = 4;
/// Batches posted on one clip before asking for the next (a 5–10 s clip at one a second).
const BATCHES_PER_CLIP: usize = 6;

/// One trainer on /watch: the next clip, batches of presses on its frames, the next clip;
/// with no unwatched clip left, more presses on the last one (the page replays it).
async fn run_watcher(
    addr: std::net::SocketAddr,
    token: String,
    index: usize,
    deadline: Instant,
    pace: Option<Pace>,
) -> Tally {
    let mut tally = Tally::default();
    let mut sequence = 0u64;
    let mut turns = Turns::new(addr, token, deadline, pace);
    let mut clip: Option<WatchClip> = None;
    let mut batches_left = 0;
    // Presses sent on the clip shown: the server stores a bounded number per clip.
    let mut pressed_on_clip = 0i64;
    loop {
        match turns.next(&mut tally).await {
            Turn::Stop => break,
            Turn::Retry => continue,
            Turn::Go => {}
        }
        if batches_left == 0 {
            let exclude = clip
                .as_ref()
                .map(|c| format!("&exclude={}", c.clip_id))
                .unwrap_or_default();
            let sent = Instant::now();
            let answer = turns
                .send(
                    axum::http::Method::GET,
                    &format!("/api/v1/watch/next?experiment=1{exclude}"),
                    None,
                    None,
                )
                .await;
            tally.latencies_us.push(micros(sent));
            match answer {
                Ok((axum::http::StatusCode::OK, body)) => {
                    match serde_json::from_slice::<WatchClip>(&body) {
                        Ok(next) => {
                            if clip.as_ref().is_none_or(|c| c.clip_id != next.clip_id) {
                                pressed_on_clip = 0;
                            }
                            clip = Some(next)
                        }
                        Err(_) => tally.errors += 1,
                    }
                }
                Ok((axum::http::StatusCode::NO_CONTENT, _)) => tally.no_task += 1,
                Ok(_) => tally.errors += 1,
                Err(_) => {
                    tally.errors += 1;
                    continue;
                }
            }
            batches_left = BATCHES_PER_CLIP;
        }
        let Some(shown) = clip.as_ref() else {
            tokio::time::sleep(Duration::from_millis(5)).await;
            continue;
        };
        // At the clip's bound (replaying the last clip while none is new): wait for the
        // next clip, as a trainer who has pressed all they would on a replay.
        let most = shown.frames.max(1) * crate::store::MAX_PRESSES_PER_CLIP_FRAME;
        if pressed_on_clip + PRESSES_PER_BATCH as i64 > most {
            batches_left = 0;
            tokio::time::sleep(Duration::from_millis(5)).await;
            continue;
        }
        pressed_on_clip += PRESSES_PER_BATCH as i64;
        let now_ms = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_millis() as i64);
        let presses: Vec<serde_json::Value> = (0..PRESSES_PER_BATCH)
            .map(|_| {
                sequence += 1;
                serde_json::json!({
                    "id": format!("load-{index}-{sequence}"),
                    "frame": (sequence as i64 * 7) % shown.frames.max(1),
                    "word": if sequence.is_multiple_of(3) { "bad" } else { "good" },
                    "at_ms": now_ms,
                    "display_fps": shown.fps,
                })
            })
            .collect();
        let body = serde_json::json!({"presses": presses}).to_string();
        let sent = Instant::now();
        let answer = turns
            .send(
                axum::http::Method::POST,
                &format!("/api/v1/watch/{}/presses", shown.clip_id),
                None,
                Some(body),
            )
            .await;
        tally.batch_latencies_us.push(micros(sent));
        batches_left -= 1;
        match answer {
            Ok((axum::http::StatusCode::OK, body)) => {
                match serde_json::from_slice::<PressReceipt>(&body) {
                    // Every id is new: a duplicate would be a press stored twice or lost.
                    Ok(r) if r.duplicates == 0 && r.accepted == PRESSES_PER_BATCH => {
                        tally.pressed += r.accepted
                    }
                    _ => tally.errors += 1,
                }
            }
            Ok(_) | Err(_) => tally.errors += 1,
        }
    }
    tally
}

fn micros(since: Instant) -> u32 {
    since.elapsed().as_micros().min(u32::MAX as u128) as u32
}

fn percentile_ms(values: &mut [u32], q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.sort_unstable();
    let rank = ((values.len() as f64 * q).ceil() as usize).clamp(1, values.len()) - 1;
    round3(values[rank] as f64 / 1000.0)
}

fn round1(x: f64) -> f64 {
    (x * 10.0).round() / 10.0
}

fn round3(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}

/// VmHWM from /proc (Linux); `None` elsewhere.
fn peak_rss_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(round1(kb / 1024.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_take_the_nearest_rank() {
        let mut v: Vec<u32> = (1..=100).map(|x| x * 1000).collect();
        assert_eq!(percentile_ms(&mut v, 0.50), 50.0);
        assert_eq!(percentile_ms(&mut v, 0.99), 99.0);
        assert_eq!(percentile_ms(&mut [], 0.99), 0.0);
    }
}
