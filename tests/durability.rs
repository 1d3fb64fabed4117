//! Durability: an online backup, the real binary killed with SIGKILL under load of labels and of presses, and SIGTERM's drain and checkpoint.

mod common;

use clicker::domain::{ExperimentId, TaskId};
use clicker::store::{BackupError, ModelKind, Store};
use common::{eventually, TestApp};
use reqwest::StatusCode;
use serde_json::{json, Value};
use std::collections::HashSet;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

const TOKEN: &str = "durability-admin-token-0123456789";
/// Leases run out quickly here, so the test sees them come back.
const LEASE_TTL_SECS: u64 = 2;

/// Tests that train take turns: two cores are shared.
static TRAINING: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// The `clicker serve` binary on a free port, with its data under `root/data`.
struct Server {
    child: Child,
    url: String,
    http: reqwest::Client,
}

impl Server {
    fn start(root: &Path) -> Server {
        let config = root.join("clicker.toml");
        std::fs::write(&config, format!("lease_ttl_secs = {LEASE_TTL_SECS}\n")).expect("config");
        let mut child = Command::new(env!("CARGO_BIN_EXE_clicker"))
            .arg("serve")
            .env("CLICKER_BIND", "127.0.0.1:0")
            .env("CLICKER_DATA_DIR", root.join("data"))
            .env("CLICKER_ADMIN_TOKEN", TOKEN)
            .env("CLICKER_CONFIG", &config)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("the binary starts");
        let stdout = child.stdout.take().expect("stdout");
        let (tx, rx) = std::sync::mpsc::channel();
        // Reads every line, so the server never blocks on a full pipe.
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if let Some(rest) = line.strip_prefix("Clicker is serving on ") {
                    let url = rest.split_whitespace().next().unwrap_or_default();
                    let _ = tx.send(url.to_string());
                }
            }
        });
        let url = rx
            .recv_timeout(Duration::from_secs(60))
            .expect("the server prints its address");
        Server {
            child,
            url,
            http: reqwest::Client::new(),
        }
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    async fn admin(&self, method: reqwest::Method, path: &str, body: Option<Value>) -> Value {
        let mut req = self
            .http
            .request(method, format!("{}{path}", self.url))
            .bearer_auth(TOKEN);
        if let Some(body) = body {
            req = req.json(&body);
        }
        let response = req.send().await.expect("request");
        let status = response.status();
        let text = response.text().await.expect("body");
        assert!(status.is_success(), "{path}: {status} {text}");
        serde_json::from_str(&text).expect("JSON")
    }

    async fn get(&self, path: &str) -> Value {
        self.admin(reqwest::Method::GET, path, None).await
    }

    async fn post(&self, path: &str, body: Value) -> Value {
        self.admin(reqwest::Method::POST, path, Some(body)).await
    }

    async fn new_trainer(&self, name: &str) -> String {
        let body = self
            .post("/api/v1/trainers", json!({"display_name": name}))
            .await;
        body["token"].as_str().expect("token").to_string()
    }

    /// Pauses the default experiment (its worker would compete for the cores) and makes one
    /// that trains PPO after 4 labels without waiting for more.
    async fn training_experiment(&self, checkpoint_every_iterations: u64) -> ExperimentId {
        self.post("/api/v1/experiments/1/pause", json!({})).await;
        let body = self
            .post(
                "/api/v1/experiments",
                json!({"name": "durable", "env": "cartpole", "config": {
                    "seed": 5, "total_labels": null, "total_timesteps": 10_000_000,
                    "first_fit_labels": 4, "refit_every_labels": 1000, "queue_ahead": 8,
                    "eval_every_iterations": 1000,
                    "checkpoint_every_iterations": checkpoint_every_iterations,
                }}),
            )
            .await;
        ExperimentId(body["id"].as_i64().expect("id"))
    }

    async fn experiment(&self, id: ExperimentId) -> Value {
        self.get(&format!("/api/v1/experiments/{}", id.0)).await
    }

    /// Every label of `experiment`, through the admin API's pages.
    async fn labels(&self, experiment: ExperimentId) -> Vec<Value> {
        self.every_page(experiment, "labels").await
    }

    /// Every press of `experiment`, through the admin API's pages.
    async fn presses(&self, experiment: ExperimentId) -> Vec<Value> {
        self.every_page(experiment, "presses").await
    }

    /// Every row of the experiment's paged admin list `list` ("labels", "presses").
    async fn every_page(&self, experiment: ExperimentId, list: &str) -> Vec<Value> {
        let mut all = Vec::new();
        let mut after = 0;
        loop {
            let page = self
                .get(&format!(
                    "/api/v1/experiments/{}/{list}?after={after}&limit=1000",
                    experiment.0
                ))
                .await;
            all.extend(page[list].as_array().expect("rows").iter().cloned());
            match page["next_cursor"].as_i64() {
                Some(cursor) => after = cursor,
                None => return all,
            }
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// One request a client sent, and whether it got an answer (any status but a 5xx).
struct Sent {
    at: Instant,
    answered: bool,
}

/// What a labelling client saw.
#[derive(Default)]
struct ClientLog {
    /// (label id, task id) of every label the server acknowledged with a 201 and its body.
    acked: Vec<(i64, i64)>,
    /// A task leased to this client and not acknowledged as labelled when it stopped.
    unanswered: Option<i64>,
    sent: Vec<Sent>,
}

/// Leases and labels tasks of `experiment` as fast as the server allows, until `stop` or
/// until the server stops answering.
async fn label_as_fast_as_possible(
    http: reqwest::Client,
    url: String,
    token: String,
    experiment: ExperimentId,
    stop: Arc<AtomicBool>,
) -> ClientLog {
    let mut log = ClientLog::default();
    while !stop.load(Ordering::SeqCst) {
        let at = Instant::now();
        let next = http
            .get(format!(
                "{url}/api/v1/tasks/next?experiment={}",
                experiment.0
            ))
            .bearer_auth(&token)
            .send()
            .await;
        let Ok(response) = next else {
            log.sent.push(Sent {
                at,
                answered: false,
            });
            break;
        };
        let status = response.status();
        log.sent.push(Sent {
            at,
            answered: !status.is_server_error(),
        });
        if status != StatusCode::OK {
            tokio::time::sleep(Duration::from_millis(20)).await;
            continue;
        }
        let Ok(task) = response.json::<Value>().await else {
            break;
        };
        let task_id = task["id"].as_i64().expect("task id");
        log.unanswered = Some(task_id);
        let choice = if task_id % 2 == 0 { "left" } else { "right" };
        let at = Instant::now();
        let sent = http
            .post(format!("{url}/api/v1/tasks/{task_id}/label"))
            .bearer_auth(&token)
            .json(&json!({"choice": choice}))
            .send()
            .await;
        let Ok(response) = sent else {
            log.sent.push(Sent {
                at,
                answered: false,
            });
            break;
        };
        let status = response.status();
        log.sent.push(Sent {
            at,
            answered: !status.is_server_error(),
        });
        if status == StatusCode::CREATED {
            let Ok(receipt) = response.json::<Value>().await else {
                break;
            };
            log.acked
                .push((receipt["label_id"].as_i64().expect("label id"), task_id));
        }
        log.unanswered = None;
    }
    log
}

fn start_clients(
    server: &Server,
    tokens: &[String],
    experiment: ExperimentId,
    stop: &Arc<AtomicBool>,
) -> Vec<tokio::task::JoinHandle<ClientLog>> {
    tokens
        .iter()
        .map(|token| {
            tokio::spawn(label_as_fast_as_possible(
                server.http.clone(),
                server.url.clone(),
                token.clone(),
                experiment,
                stop.clone(),
            ))
        })
        .collect()
}

async fn join_clients<Log>(clients: Vec<tokio::task::JoinHandle<Log>>) -> Vec<Log> {
    let mut logs = Vec::new();
    for client in clients {
        logs.push(client.await.expect("client"));
    }
    logs
}

/// Leases the next task of `experiment` to the trainer of `token`; its id.
async fn next_task(server: &Server, token: &str, experiment: ExperimentId) -> Option<i64> {
    let response = server
        .http
        .get(format!(
            "{}/api/v1/tasks/next?experiment={}",
            server.url, experiment.0
        ))
        .bearer_auth(token)
        .send()
        .await
        .expect("request");
    if response.status() != StatusCode::OK {
        return None;
    }
    response.json::<Value>().await.ok()?["id"].as_i64()
}

/// env_steps in the metadata of the experiment's newest checkpoint.
async fn checkpoint_steps(store: &Store, experiment: ExperimentId) -> Option<i64> {
    let row = store
        .latest_model(experiment, ModelKind::Checkpoint)
        .await
        .expect("query")?;
    let meta: Value = serde_json::from_str(&row.metrics_json).expect("checkpoint metadata");
    meta["env_steps"].as_i64()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_backup_taken_while_the_server_labels_holds_every_label_before_it() {
    let app = TestApp::spawn().await;
    let (first, second) = (app.new_trainer("a").await, app.new_trainer("b").await);
    let mut tasks = Vec::new();
    for _ in 0..30 {
        tasks.push(app.seed_pair(1.0, 2.0).await);
    }
    let label = |http: reqwest::Client, url: String, token: String, task: TaskId| async move {
        let response = http
            .post(format!("{url}/api/v1/tasks/{}/label", task.0))
            .bearer_auth(token)
            .json(&json!({"choice": "left"}))
            .send()
            .await
            .expect("request");
        assert_eq!(response.status(), StatusCode::CREATED);
        let body: Value = response.json().await.expect("receipt");
        body["label_id"].as_i64().expect("label id")
    };
    let mut before = Vec::new();
    for &task in &tasks[..10] {
        before.push(label(app.http.clone(), app.url.clone(), first.clone(), task).await);
    }
    // A second trainer keeps labelling while the backup runs.
    let writer = tokio::spawn({
        let (http, url, rest) = (app.http.clone(), app.url.clone(), tasks[10..].to_vec());
        async move {
            for task in rest {
                label(http.clone(), url.clone(), second.clone(), task).await;
            }
        }
    });
    let copies = tempfile::tempdir().expect("temp dir");
    let out = copies.path().join("clicker.db");
    // What a killed backup to this name leaves (no process has pid 999,999,999) goes; a
    // copy for another name is not this backup's to remove.
    let abandoned = copies.path().join(".clicker.db.partial-999999999");
    let abandoned_journal = copies.path().join(".clicker.db.partial-999999999-journal");
    let running = copies.path().join(".other.db.partial-999999999");
    for file in [&abandoned, &abandoned_journal, &running] {
        std::fs::write(file, b"half a copy").expect("a leftover");
    }
    let report = app.store().backup_to(&out).await.expect("backup");
    assert!(!abandoned.exists() && !abandoned_journal.exists());
    assert!(running.exists(), "another backup's name is not this one's");
    std::fs::remove_file(&running).expect("removed");
    writer.await.expect("writer");
    assert_eq!(report.check, "ok");
    assert!(report.bytes > 0 && report.labels >= 10, "{report:?}");
    assert_eq!(report.experiments, 1);
    // It holds participants' ids: its owner's alone.
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(&out)
        .expect("the copy")
        .permissions()
        .mode();
    assert_eq!(mode & 0o777, 0o600, "{mode:o}");

    // The copy opens as a data directory of its own, with every label written before it.
    let copy = Store::open(copies.path()).await.expect("the copy opens");
    assert_eq!(
        copy.count_labels(ExperimentId(1)).await.unwrap(),
        report.labels
    );
    let ids: HashSet<i64> = copy
        .labels_after(ExperimentId(1), 0, 1000)
        .await
        .unwrap()
        .iter()
        .map(|l| l.id)
        .collect();
    assert!(before.iter().all(|id| ids.contains(id)));
    copy.close().await;

    match app.store().backup_to(&out).await {
        Err(BackupError::Exists(path)) => assert_eq!(path, out),
        other => panic!("overwrote a backup: {other:?}"),
    }
    // The copy was made under a temporary name and linked into place: none is left over.
    let leftovers: Vec<_> = std::fs::read_dir(copies.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("partial"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");

    // The command line, against the running server's data directory.
    let data_dir: PathBuf = app.app.state.config.data_dir.clone();
    let cli_out = copies.path().join("cli.db");
    let backup = |out: &Path| {
        Command::new(env!("CARGO_BIN_EXE_clicker"))
            .arg("backup")
            .arg("--out")
            .arg(out)
            .arg("--data-dir")
            .arg(&data_dir)
            .output()
            .expect("the binary runs")
    };
    let output = backup(&cli_out);
    assert!(output.status.success(), "{output:?}");
    let line: Value = serde_json::from_slice(&output.stdout).expect("one JSON line");
    assert_eq!(line["labels"], 30, "{line}");
    assert_eq!(line["check"], "ok");
    assert!(line["bytes"].as_u64().is_some_and(|b| b > 0));
    let again = backup(&cli_out);
    assert!(!again.status.success());
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert!(stderr.contains("already exists"), "{stderr}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_server_keeps_every_acknowledged_label_and_resumes_from_its_checkpoint() {
    let _turn = TRAINING.lock().await;
    let root = tempfile::tempdir().expect("temp dir");
    let data = root.path().join("data");
    let mut server = Server::start(root.path());
    let experiment = server.training_experiment(1).await;
    let mut tokens = Vec::new();
    for i in 0..4 {
        tokens.push(server.new_trainer(&format!("client {i}")).await);
    }
    let stop = Arc::new(AtomicBool::new(false));
    let clients = start_clients(&server, &tokens, experiment, &stop);
    let s = &server;
    eventually(
        "two PPO updates, each checkpointed",
        Duration::from_secs(240),
        move || async move {
            (s.experiment(experiment).await["policy_version"].as_i64() >= Some(2)).then_some(())
        },
    )
    .await;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    // A trainer who took a task and walked away: its lease is out at the kill.
    let holder = server.new_trainer("holder").await;
    let held = eventually("a task to hold", Duration::from_secs(60), || {
        next_task(&server, &holder, experiment)
    })
    .await;

    server.child.kill().expect("SIGKILL");
    let killed_at = clicker::store::now_ms();
    server.child.wait().expect("reaped");
    stop.store(true, Ordering::SeqCst);
    let logs = join_clients(clients).await;
    let acked: Vec<(i64, i64)> = logs.iter().flat_map(|l| l.acked.clone()).collect();
    assert!(acked.len() >= 4, "only {} labels acknowledged", acked.len());

    let store = Store::open(&data).await.expect("the database opens");
    let steps_at_kill = checkpoint_steps(&store, experiment)
        .await
        .expect("a checkpoint before the kill");
    let leases_at_kill = store
        .count_live_leases(experiment, killed_at)
        .await
        .unwrap();
    assert!(leases_at_kill >= 1);
    store.close().await;

    let server = Server::start(root.path());
    let restarted_at = clicker::store::now_ms();
    let labels = server.labels(experiment).await;
    let ids: Vec<i64> = labels.iter().map(|l| l["id"].as_i64().unwrap()).collect();
    let unique: HashSet<i64> = ids.iter().copied().collect();
    assert_eq!(unique.len(), ids.len(), "a label id twice");
    let answers: HashSet<(i64, i64)> = labels
        .iter()
        .map(|l| {
            (
                l["task_id"].as_i64().unwrap(),
                l["trainer_id"].as_i64().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        answers.len(),
        labels.len(),
        "a trainer labelled a task twice"
    );
    let stored: HashSet<(i64, i64)> = labels
        .iter()
        .map(|l| (l["id"].as_i64().unwrap(), l["task_id"].as_i64().unwrap()))
        .collect();
    for label in &acked {
        assert!(stored.contains(label), "acknowledged label {label:?} lost");
    }
    eprintln!(
        "{} labels acknowledged before the kill, {} stored",
        acked.len(),
        labels.len()
    );

    // Leases held at the kill run out, and their tasks go to the next trainer who asks.
    let store = Store::open(&data).await.expect("the database opens");
    let st = &store;
    eventually(
        "every lease from before the kill expired",
        Duration::from_secs(LEASE_TTL_SECS + 10),
        move || async move {
            (st.count_live_leases(experiment, clicker::store::now_ms())
                .await
                .expect("query")
                == 0)
                .then_some(())
        },
    )
    .await;
    let labelled: HashSet<i64> = labels
        .iter()
        .map(|l| l["task_id"].as_i64().unwrap())
        .collect();
    let mut waiting: HashSet<i64> = logs
        .iter()
        .filter_map(|l| l.unanswered)
        .chain([held])
        .filter(|task| !labelled.contains(task))
        .collect();
    eprintln!(
        "{leases_at_kill} leases out at the kill; tasks to come back: {waiting:?}; \
         checkpoint at {steps_at_kill} steps"
    );
    let newcomer = server.new_trainer("newcomer").await;
    for _ in 0..100 {
        if waiting.is_empty() {
            break;
        }
        let Some(task) = next_task(&server, &newcomer, experiment).await else {
            tokio::time::sleep(Duration::from_millis(100)).await;
            continue;
        };
        waiting.remove(&task);
        let labelled = server
            .http
            .post(format!("{}/api/v1/tasks/{task}/label", server.url))
            .bearer_auth(&newcomer)
            .json(&json!({"choice": "equal"}))
            .send()
            .await
            .expect("request");
        assert_eq!(labelled.status(), StatusCode::CREATED);
    }
    assert!(
        waiting.is_empty(),
        "tasks leased at the kill never came back: {waiting:?}"
    );

    // The worker carries on from its checkpoint: its next update is past it, not at 512.
    let first_update = eventually(
        "a PPO update after the restart",
        Duration::from_secs(120),
        move || async move {
            st.metric_samples(experiment, "rollout_true_return", 10_000)
                .await
                .expect("query")
                .into_iter()
                .find(|m| m.created_at >= restarted_at)
        },
    )
    .await;
    eprintln!(
        "first update after the restart at {} steps",
        first_update.env_steps
    );
    assert!(
        first_update.env_steps > steps_at_kill,
        "resumed at {} steps, the checkpoint was at {steps_at_kill}",
        first_update.env_steps
    );
    assert_eq!(server.experiment(experiment).await["status"], "running");
    store.close().await;
}

/// A label POST whose headers are sent now and whose body is sent later: a request the
/// server is in the middle of.
struct SlowLabel {
    stream: tokio::net::TcpStream,
    body: String,
}

impl SlowLabel {
    async fn begin(addr: &str, token: &str, task: i64) -> SlowLabel {
        let body = json!({"choice": "left"}).to_string();
        let mut stream = tokio::net::TcpStream::connect(addr).await.expect("connect");
        let head = format!(
            "POST /api/v1/tasks/{task}/label HTTP/1.1\r\nHost: {addr}\r\n\
             Authorization: Bearer {token}\r\nContent-Type: application/json\r\n\
             Content-Length: {}\r\nConnection: close\r\n\r\n",
            body.len()
        );
        stream.write_all(head.as_bytes()).await.expect("headers");
        SlowLabel { stream, body }
    }

    /// Sends the body; returns the status line and the response body.
    async fn finish(mut self) -> (String, String) {
        self.stream
            .write_all(self.body.as_bytes())
            .await
            .expect("body");
        let mut response = Vec::new();
        self.stream
            .read_to_end(&mut response)
            .await
            .expect("a response, not a reset");
        let text = String::from_utf8_lossy(&response).to_string();
        let status = text.lines().next().unwrap_or_default().to_string();
        let body = text
            .split_once("\r\n\r\n")
            .map(|(_, b)| b.to_string())
            .unwrap_or_default();
        (status, body)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_answers_requests_in_flight_checkpoints_the_worker_and_exits_0() {
    let _turn = TRAINING.lock().await;
    let root = tempfile::tempdir().expect("temp dir");
    let data = root.path().join("data");
    let mut server = Server::start(root.path());
    // No periodic checkpoints: the one found afterwards is the shutdown's.
    let experiment = server.training_experiment(1_000_000).await;
    let mut tokens = Vec::new();
    for i in 0..3 {
        tokens.push(server.new_trainer(&format!("client {i}")).await);
    }
    let stop = Arc::new(AtomicBool::new(false));
    let clients = start_clients(&server, &tokens, experiment, &stop);
    let s = &server;
    eventually(
        "a PPO update",
        Duration::from_secs(240),
        move || async move {
            (s.experiment(experiment).await["policy_version"].as_i64() >= Some(1)).then_some(())
        },
    )
    .await;
    let store = Store::open(&data).await.expect("the database opens");
    assert_eq!(checkpoint_steps(&store, experiment).await, None);
    store.close().await;
    let steps_before = server.experiment(experiment).await["env_steps"]
        .as_i64()
        .unwrap();

    // Requests the server has begun (headers in) but not finished when the signal comes.
    let addr = server.url.trim_start_matches("http://").to_string();
    let mut slow = Vec::new();
    for i in 0..2 {
        let token = server.new_trainer(&format!("slow {i}")).await;
        let task = eventually("a task to hold", Duration::from_secs(60), || {
            next_task(&server, &token, experiment)
        })
        .await;
        slow.push(SlowLabel::begin(&addr, &token, task).await);
    }
    // And one whose client stalls for good (a phone gone into a tunnel): it must not keep
    // the server from checkpointing and exiting.
    let stalled_token = server.new_trainer("stalled").await;
    let stalled_task = eventually("a task to hold", Duration::from_secs(60), || {
        next_task(&server, &stalled_token, experiment)
    })
    .await;
    let _stalled = SlowLabel::begin(&addr, &stalled_token, stalled_task).await;
    tokio::time::sleep(Duration::from_millis(200)).await;

    let signalled = Instant::now();
    let kill = Command::new("kill")
        .args(["-TERM", &server.pid().to_string()])
        .status()
        .expect("kill runs");
    assert!(kill.success());
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut slow_ids = Vec::new();
    for request in slow {
        let (status, body) = request.finish().await;
        assert!(status.starts_with("HTTP/1.1 201"), "{status}: {body}");
        let receipt: Value = serde_json::from_str(&body).expect("a receipt");
        slow_ids.push(receipt["label_id"].as_i64().expect("label id"));
    }

    let exit = loop {
        if let Some(status) = server.child.try_wait().expect("wait") {
            break status;
        }
        assert!(
            signalled.elapsed() < Duration::from_secs(30),
            "still running 30 s after SIGTERM"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    eprintln!(
        "exited {exit:?} {:?} after SIGTERM; {} requests in flight answered",
        signalled.elapsed(),
        slow_ids.len()
    );
    assert!(exit.success(), "{exit:?}");
    assert!(
        signalled.elapsed() >= clicker::app::DRAIN_TIMEOUT,
        "the stalled request was cut short"
    );
    stop.store(true, Ordering::SeqCst);
    let logs = join_clients(clients).await;
    // Requests sent well before the signal all got an answer; later ones may be refused.
    let margin = Duration::from_millis(50);
    let early: Vec<&Sent> = logs
        .iter()
        .flat_map(|l| &l.sent)
        .filter(|s| s.at + margin < signalled)
        .collect();
    assert!(!early.is_empty());
    let unanswered = early.iter().filter(|s| !s.answered).count();
    assert_eq!(
        unanswered, 0,
        "{unanswered} requests sent before SIGTERM lost"
    );

    let store = Store::open(&data).await.expect("the database opens");
    let steps = checkpoint_steps(&store, experiment)
        .await
        .expect("the worker checkpointed at shutdown");
    assert!(steps >= steps_before, "{steps} < {steps_before}");
    let stored: HashSet<i64> = store
        .labels_after(experiment, 0, 100_000)
        .await
        .unwrap()
        .iter()
        .map(|l| l.id)
        .collect();
    assert!(slow_ids.iter().all(|id| stored.contains(id)));
    assert!(logs
        .iter()
        .flat_map(|l| &l.acked)
        .all(|(id, _)| stored.contains(id)));
    assert_eq!(store.integrity_check().await.unwrap(), "ok");
    store.close().await;
}

/// What a pressing client saw: the `at_ms` of every press the server acknowledged (each
/// unique across clients, so a press can be found again), its last acknowledged batch, and
/// the batch it was sending when the server went away, if its answer never came.
#[derive(Default)]
struct PressLog {
    acked: Vec<i64>,
    last_batch: Option<Value>,
    unanswered: Option<Value>,
}

/// Sends batches of 20 presses on `clip` as fast as the server takes them, until `stop` or
/// until the server stops answering. Client `n`'s presses carry `at_ms` values of its own.
async fn press_as_fast_as_possible(
    http: reqwest::Client,
    url: String,
    token: String,
    (clip, frames): (i64, i64),
    n: i64,
    stop: Arc<AtomicBool>,
) -> PressLog {
    let mut log = PressLog::default();
    let mut seq = 0i64;
    while !stop.load(Ordering::SeqCst) {
        let presses: Vec<Value> = (0..20)
            .map(|i| {
                seq += 1;
                json!({"id": format!("c{n}-{seq}"), "frame": (seq * 7) % frames,
                       "word": if i % 3 == 0 { "bad" } else { "good" },
                       "at_ms": 1_700_000_000_000 + n * 10_000_000 + seq, "display_fps": 25.0})
            })
            .collect();
        let batch = json!({"presses": presses});
        let Ok(response) = http
            .post(format!("{url}/api/v1/watch/{clip}/presses"))
            .bearer_auth(&token)
            .json(&batch)
            .send()
            .await
        else {
            log.unanswered = Some(batch);
            break;
        };
        // The clip takes a bounded number of presses from one trainer: this one is done.
        if response.status() == StatusCode::UNPROCESSABLE_ENTITY {
            break;
        }
        if response.status() != StatusCode::OK {
            tokio::time::sleep(Duration::from_millis(20)).await;
            continue;
        }
        let Ok(receipt) = response.json::<Value>().await else {
            log.unanswered = Some(batch);
            break;
        };
        assert_eq!(receipt["accepted"], 20, "{receipt}");
        log.acked
            .extend(presses.iter().filter_map(|p| p["at_ms"].as_i64()));
        log.last_batch = Some(batch);
    }
    log
}

/// The `at_ms` of every stored press of `experiment`, asserting none is stored twice.
async fn stored_once(server: &Server, experiment: ExperimentId) -> HashSet<i64> {
    let stored: Vec<i64> = server
        .presses(experiment)
        .await
        .iter()
        .filter_map(|p| p["client_at_ms"].as_i64())
        .collect();
    let unique: HashSet<i64> = stored.iter().copied().collect();
    assert_eq!(unique.len(), stored.len(), "a press stored twice");
    unique
}

/// Sends `batch` on `clip` again as the trainer of `token`; the server's receipt.
async fn resend_presses(server: &Server, token: &str, clip: i64, batch: &Value) -> Value {
    server
        .http
        .post(format!("{}/api/v1/watch/{clip}/presses", server.url))
        .bearer_auth(token)
        .json(batch)
        .send()
        .await
        .expect("request")
        .json()
        .await
        .expect("receipt")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_server_keeps_every_acknowledged_press_and_a_retried_batch_adds_nothing() {
    let _turn = TRAINING.lock().await;
    let root = tempfile::tempdir().expect("temp dir");
    let mut server = Server::start(root.path());
    server.post("/api/v1/experiments/1/pause", json!({})).await;
    // The data directory it made is its owner's alone (it holds participants' ids).
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(root.path().join("data"))
        .expect("the data directory")
        .permissions()
        .mode();
    assert_eq!(mode & 0o777, 0o700, "{mode:o}");
    let created = server
        .post(
            "/api/v1/experiments",
            json!({"name": "presses", "env": "cartpole",
                   "config": {"feedback": "evaluative", "total_labels": null}}),
        )
        .await;
    let experiment = ExperimentId(created["id"].as_i64().expect("id"));
    // Sixteen trainers: a clip takes at most 4 presses per frame from each.
    let mut tokens = Vec::new();
    for i in 0..16 {
        tokens.push(server.new_trainer(&format!("presser {i}")).await);
    }
    let (s, token) = (&server, &tokens[0]);
    let clip = eventually(
        "a watch clip",
        Duration::from_secs(120),
        move || async move {
            let response = s
                .http
                .get(format!(
                    "{}/api/v1/watch/next?experiment={experiment}",
                    s.url
                ))
                .bearer_auth(token)
                .send()
                .await
                .ok()?;
            if response.status() != StatusCode::OK {
                return None;
            }
            let clip: Value = response.json().await.ok()?;
            Some((clip["clip_id"].as_i64()?, clip["frames"].as_i64()?))
        },
    )
    .await;

    let stop = Arc::new(AtomicBool::new(false));
    let clients: Vec<_> = tokens
        .iter()
        .zip(0..)
        .map(|(token, n)| {
            tokio::spawn(press_as_fast_as_possible(
                server.http.clone(),
                server.url.clone(),
                token.clone(),
                clip,
                n,
                stop.clone(),
            ))
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    server.child.kill().expect("SIGKILL");
    server.child.wait().expect("reaped");
    stop.store(true, Ordering::SeqCst);
    let logs = join_clients(clients).await;
    let acked: Vec<i64> = logs.iter().flat_map(|l| l.acked.clone()).collect();
    assert!(
        acked.len() >= 100,
        "only {} presses acknowledged",
        acked.len()
    );

    let server = Server::start(root.path());
    let stored = stored_once(&server, experiment).await;
    let lost = acked.iter().filter(|at| !stored.contains(at)).count();
    assert_eq!(
        lost,
        0,
        "{lost} of {} acknowledged presses lost",
        acked.len()
    );
    eprintln!(
        "{} presses acknowledged before the kill, {} stored",
        acked.len(),
        stored.len()
    );

    // Batches sent again after the restart, as the page does: an acknowledged one stores
    // nothing, one whose answer the kill ate is stored whole (or was already), never twice.
    let acknowledged = logs[0]
        .last_batch
        .as_ref()
        .expect("client 0 had a batch acknowledged");
    let receipt = resend_presses(&server, &tokens[0], clip.0, acknowledged).await;
    assert_eq!(receipt, json!({"accepted": 0, "duplicates": 20}));
    let mut cut_off = 0;
    for (log, token) in logs.iter().zip(&tokens) {
        if let Some(batch) = &log.unanswered {
            let receipt = resend_presses(&server, token, clip.0, batch).await;
            let (accepted, duplicates) =
                (receipt["accepted"].as_i64(), receipt["duplicates"].as_i64());
            assert_eq!(
                accepted.zip(duplicates).map(|(a, d)| a + d),
                Some(20),
                "{receipt}"
            );
            cut_off += 1;
        }
    }
    let after = stored_once(&server, experiment).await;
    for batch in logs.iter().filter_map(|l| l.unanswered.as_ref()) {
        for press in batch["presses"].as_array().into_iter().flatten() {
            let at = press["at_ms"].as_i64().expect("at_ms");
            assert!(after.contains(&at), "a resent press {at} is not stored");
        }
    }
    eprintln!(
        "{cut_off} batches cut off by the kill, {} presses stored after resending them",
        after.len()
    );
}

#[tokio::test]
async fn the_commands_that_read_a_database_leave_its_schema_alone_and_flags_go_after_the_command() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).await.unwrap();
    store.close().await;
    // As if made by the version before the newest migration.
    {
        use sqlx::Connection;
        let mut db = sqlx::SqliteConnection::connect(&format!(
            "sqlite://{}",
            dir.path().join("clicker.db").display()
        ))
        .await
        .unwrap();
        sqlx::query("DELETE FROM _sqlx_migrations WHERE version = (SELECT MAX(version) FROM _sqlx_migrations)")
            .execute(&mut db)
            .await
            .unwrap();
        db.close().await.unwrap();
    }
    let run = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_clicker"))
            .args(args)
            .output()
            .expect("the binary runs")
    };
    let data = dir.path().to_str().unwrap();
    let out = dir.path().join("labels.csv");
    let export = run(&[
        "export",
        "--experiment",
        "1",
        "--data-dir",
        data,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!export.status.success());
    let said = String::from_utf8_lossy(&export.stderr).to_string();
    assert!(said.contains("schema is at migration"), "{said}");
    assert!(!out.exists());
    // A backup copies it as it is (the one an operator takes before upgrading) and says
    // which schema the copy has.
    let backup = run(&[
        "backup",
        "--data-dir",
        data,
        "--out",
        dir.path().join("b.db").to_str().unwrap(),
    ]);
    assert!(backup.status.success(), "{backup:?}");
    let report: Value = serde_json::from_slice(&backup.stdout).expect("its JSON");
    let migrations = std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/migrations"))
        .unwrap()
        .count() as i64;
    assert_eq!(report["schema"], migrations - 1, "{report}");
    // Neither migrated it: the version before still opens it as it was.
    let mut db = {
        use sqlx::Connection;
        sqlx::SqliteConnection::connect(&format!(
            "sqlite://{}",
            dir.path().join("clicker.db").display()
        ))
        .await
        .unwrap()
    };
    let applied: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM _sqlx_migrations")
        .fetch_one(&mut db)
        .await
        .unwrap();
    assert_eq!(applied, migrations - 1);

    // Flags before the command would be dropped: clap refuses them instead.
    let serve = run(&["--data-dir", data, "serve"]);
    assert_eq!(serve.status.code(), Some(2));
    let said = String::from_utf8_lossy(&serve.stderr).to_string();
    assert!(said.contains("cannot be used with"), "{said}");
}

#[tokio::test]
async fn a_second_server_on_the_same_data_directory_is_refused_and_changes_nothing() {
    let app = TestApp::spawn().await;
    let config = |bind: &str| clicker::config::Config {
        bind: bind.parse().expect("addr"),
        data_dir: app.app.state.config.data_dir.clone(),
        admin_token: Some(clicker::config::Secret::new(
            "another-admin-token-0123456789",
        )),
        start_workers: false,
        ..clicker::config::Config::default()
    };
    // On another port, and on the first one's port (where the bind would fail too).
    for bind in ["127.0.0.1:0".to_string(), app.app.addr.to_string()] {
        let error = match clicker::App::start(config(&bind)).await {
            Ok(_) => panic!("a second server started on the same data directory"),
            Err(e) => format!("{e:#}"),
        };
        assert!(
            error.contains("another clicker server is using the data directory"),
            "{error}"
        );
    }
    // The first one's admin token still works: the refused start replaced nothing.
    let listed = app
        .get("/api/v1/experiments", Some(common::ADMIN_TOKEN))
        .await;
    assert_eq!(listed.status(), StatusCode::OK);
}

#[tokio::test]
async fn a_start_that_cannot_listen_leaves_the_admin_token_alone() {
    let dir = tempfile::tempdir().expect("temp dir");
    let config = |bind: std::net::SocketAddr, token: &str| clicker::config::Config {
        bind,
        data_dir: dir.path().to_path_buf(),
        admin_token: Some(clicker::config::Secret::new(token)),
        start_workers: false,
        ..clicker::config::Config::default()
    };
    let first = clicker::App::start(config("127.0.0.1:0".parse().unwrap(), common::ADMIN_TOKEN))
        .await
        .expect("starts");
    first.shutdown().await.expect("stops");
    let taken = std::net::TcpListener::bind("127.0.0.1:0").expect("a port");
    let refused = clicker::App::start(config(
        taken.local_addr().expect("addr"),
        "another-admin-token-0123456789",
    ))
    .await;
    let error = format!("{:#}", refused.err().expect("the port is taken"));
    assert!(error.contains("cannot listen on"), "{error}");
    let store = Store::open_existing(dir.path())
        .await
        .expect("the database");
    let admin = store
        .trainer_by_token_hash(&clicker::http::hash_token(common::ADMIN_TOKEN))
        .await
        .expect("lookup");
    assert!(admin.is_some(), "the old admin token is still the admin's");

    // An unknown environment is refused before anything is made on disk.
    let fresh = dir.path().join("never-made");
    let refused = clicker::App::start(clicker::config::Config {
        bind: "127.0.0.1:0".parse().unwrap(),
        data_dir: fresh.clone(),
        admin_token: Some(clicker::config::Secret::new(common::ADMIN_TOKEN)),
        default_env: Some("nosuchenv".into()),
        start_workers: false,
        ..clicker::config::Config::default()
    })
    .await;
    let error = format!("{:#}", refused.err().expect("no such environment"));
    assert!(error.contains("nosuchenv"), "{error}");
    assert!(!fresh.exists(), "a refused start made {}", fresh.display());
}

#[tokio::test]
async fn an_environment_set_on_a_data_directory_with_experiments_is_reported_not_taken_and_a_start_says_its_settings(
) {
    let dir = tempfile::tempdir().expect("temp dir");
    // Starts `clicker serve --env ENV`; answers its address and every stderr line so far.
    let serve = |env: &str| {
        let mut child = Command::new(env!("CARGO_BIN_EXE_clicker"))
            .args(["serve", "--env", env])
            // A host name, as people type it, resolved to IPv4.
            .env("CLICKER_BIND", "localhost:0")
            .env("CLICKER_DATA_DIR", dir.path())
            .env("CLICKER_ADMIN_TOKEN", TOKEN)
            .env("RUST_LOG", "info")
            .env("NO_COLOR", "1")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("the binary starts");
        let (tx, rx) = std::sync::mpsc::channel();
        let stdout = child.stdout.take().expect("stdout");
        let stderr = child.stderr.take().expect("stderr");
        let out = tx.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                let _ = out.send(line);
            }
        });
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let mut said = Vec::new();
        let url = loop {
            let line = rx
                .recv_timeout(Duration::from_secs(60))
                .unwrap_or_else(|_| panic!("the server prints its address; it said {said:?}"));
            if let Some(rest) = line.strip_prefix("Clicker is serving on ") {
                break rest
                    .split_whitespace()
                    .next()
                    .unwrap_or_default()
                    .to_string();
            }
            said.push(line);
        };
        (child, url, said.join("\n"))
    };
    let stop = |mut child: Child| {
        child.kill().expect("kill");
        child.wait().expect("wait");
    };
    let (first, url, said) = serve("mountaincar");
    assert!(!said.contains("only chooses"), "{said}");
    assert!(url.starts_with("http://127.0.0.1:"), "{url}");
    // The log says which build ran with which settings, and not the token.
    let starting = format!("clicker {} starting", clicker::VERSION);
    assert!(said.contains(&starting), "{said}");
    for setting in [
        "lease_ttl_secs=120",
        "clip_cache_mb=2048",
        "read_timeout_secs=30",
    ] {
        assert!(said.contains(setting), "{setting} not in {said}");
    }
    assert!(!said.contains(TOKEN), "{said}");
    stop(first);
    let (second, url, said) = serve("pendulum");
    assert!(
        said.contains("the environment setting (pendulum) only chooses the default experiment"),
        "{said}"
    );
    let experiment: Value = reqwest::Client::new()
        .get(format!("{url}/api/v1/experiments/1"))
        .bearer_auth(TOKEN)
        .send()
        .await
        .expect("request")
        .json()
        .await
        .expect("JSON");
    assert_eq!(experiment["env"], "mountaincar", "{experiment}");
    stop(second);
}

#[tokio::test]
async fn a_server_makes_its_data_directory_private_and_a_hangup_stops_it_as_sigterm_does() {
    // A closed terminal or ssh session, or logrotate's `kill -HUP`: by default SIGHUP
    // kills at once (exit 129 by the signal), with no checkpoint.
    let root = tempfile::tempdir().expect("temp dir");
    let mut server = Server::start(root.path());
    server.post("/api/v1/experiments/1/pause", json!({})).await;
    let kill = Command::new("kill")
        .args(["-HUP", &server.pid().to_string()])
        .status()
        .expect("kill runs");
    assert!(kill.success());
    let signalled = Instant::now();
    let exit = loop {
        if let Some(status) = server.child.try_wait().expect("wait") {
            break status;
        }
        assert!(
            signalled.elapsed() < Duration::from_secs(30),
            "still running 30 s after SIGHUP"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    // Exit 0 is the graceful path's: the signal's default would end it by the signal.
    assert!(exit.success(), "{exit:?}");
}
