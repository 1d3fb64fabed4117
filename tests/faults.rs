//! Faults inside one process: a panicking or failing worker fails its experiment alone, and a full disk answers 507 without corrupting the database.

mod common;

use clicker::config::ExperimentConfig;
use clicker::domain::{Choice, ExperimentId, TrainerId};
use clicker::store::{ExperimentStatus, ModelKind, NewExperiment, NewLabel, Role, Store};
use common::{eventually, TestApp, ADMIN_TOKEN};
use reqwest::StatusCode;
use serde_json::{json, Value};
use std::time::Duration;

const DEFAULT: ExperimentId = ExperimentId(1);

/// Tests that run training workers take turns: two cores are shared.
static TRAINING: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// An experiment that trains PPO after 4 labels without waiting for more, checkpointing
/// every iteration.
fn training_experiment() -> ExperimentConfig {
    ExperimentConfig {
        seed: 5,
        total_labels: None,
        total_timesteps: Some(10_000_000),
        first_fit_labels: Some(4),
        refit_every_labels: 1000,
        queue_ahead: 4,
        eval_every_iterations: 1000,
        checkpoint_every_iterations: 1,
        ..ExperimentConfig::default()
    }
}

/// Labels `n` tasks of `experiment` as `trainer` as soon as the worker queues them.
async fn label_tasks(store: &Store, trainer: TrainerId, experiment: ExperimentId, n: usize) {
    for _ in 0..n {
        let task = eventually(
            "a task to label",
            Duration::from_secs(180),
            move || async move {
                store
                    .lease_next_task(trainer, Some(experiment), &[], false, 60_000)
                    .await
                    .expect("lease")
            },
        )
        .await;
        store
            .insert_label(&NewLabel {
                task: task.id,
                trainer,
                choice: Choice::Left,
                response_ms: Some(1),
                idempotency_key: None,
                playback: Default::default(),
            })
            .await
            .expect("label stored");
    }
}

async fn status_of(store: &Store, id: ExperimentId) -> (ExperimentStatus, Option<String>) {
    let row = store.experiment(id).await.expect("query").expect("exists");
    (row.status, row.error)
}

/// The admin page of `experiment`, as a signed-in admin sees it.
async fn dashboard_page(app: &TestApp, experiment: ExperimentId) -> String {
    let session = app.admin_session().await;
    let page = app
        .get_page(
            &format!("/admin/experiments/{}", experiment.0),
            Some(&session.cookie),
        )
        .await;
    assert_eq!(page.status(), StatusCode::OK);
    page.text().await.expect("body")
}

/// The server and the default experiment's worker carry on.
async fn the_rest_still_runs(app: &TestApp) {
    assert_eq!(
        status_of(app.store(), DEFAULT).await,
        (ExperimentStatus::Running, None)
    );
    assert!(app.app.state.workers.is_running(DEFAULT));
    assert_eq!(app.get("/healthz", None).await.status(), StatusCode::OK);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panicking_worker_fails_its_experiment_alone_and_resumes_from_its_checkpoint() {
    let _turn = TRAINING.lock().await;
    let app = TestApp::spawn_with(|c| c.start_workers = true).await;
    let store = app.store().clone();
    let faulty = app
        .experiment_configured("faulty", training_experiment())
        .await;
    let trainer = store
        .create_trainer("labeller", Role::Trainer, "labeller-hash")
        .await
        .expect("trainer");
    label_tasks(&store, trainer, faulty, 4).await;
    let s = &store;
    eventually(
        "a checkpoint after two PPO updates",
        Duration::from_secs(240),
        move || async move {
            s.latest_model(faulty, ModelKind::Checkpoint)
                .await
                .expect("query")
                .filter(|m| m.version >= 2)
        },
    )
    .await;

    clicker::worker::inject_panic(faulty);
    let error = eventually(
        "the experiment failed",
        Duration::from_secs(60),
        move || async move {
            match status_of(s, faulty).await {
                (ExperimentStatus::Failed, error) => Some(error),
                _ => None,
            }
        },
    )
    .await
    .expect("a failed experiment says why");
    assert!(error.contains("injected fault"), "{error}");
    // The thread ends just after it records the failure.
    let workers = &app.app.state.workers;
    eventually(
        "the worker thread ended",
        Duration::from_secs(10),
        move || async move { (!workers.is_running(faulty)).then_some(()) },
    )
    .await;
    the_rest_still_runs(&app).await;
    let page = dashboard_page(&app, faulty).await;
    assert!(page.contains("The experiment failed"), "no failure shown");
    assert!(
        page.contains("injected fault: experiment"),
        "no message shown"
    );

    // Where the failed worker left off: its last checkpoint, and the series so far.
    let checkpoint = store
        .latest_model(faulty, ModelKind::Checkpoint)
        .await
        .unwrap()
        .unwrap();
    let meta: Value = serde_json::from_str(&checkpoint.metrics_json).unwrap();
    let checkpoint_steps = meta["env_steps"].as_i64().expect("env_steps");
    let before = store
        .metric_samples(faulty, "rollout_true_return", 10_000)
        .await
        .unwrap()
        .len();

    let response = app
        .post_json(
            &format!("/api/v1/experiments/{}/resume", faulty.0),
            Some(ADMIN_TOKEN),
            &json!({}),
        )
        .await;
    assert_eq!(response.status(), StatusCode::OK);
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["status"], "running");
    assert_eq!(body["error"], Value::Null);
    let first_new = eventually(
        "a PPO update after the resume",
        Duration::from_secs(120),
        move || async move {
            let samples = s
                .metric_samples(faulty, "rollout_true_return", 10_000)
                .await
                .unwrap();
            samples.get(before).copied()
        },
    )
    .await;
    eprintln!(
        "checkpoint at {checkpoint_steps} steps; first update after the resume at {}",
        first_new.env_steps
    );
    // A worker started from scratch would record its first update at 512 steps.
    assert!(
        first_new.env_steps > checkpoint_steps,
        "resumed at {} steps, the checkpoint was at {checkpoint_steps}",
        first_new.env_steps
    );
    assert!(app.app.state.workers.is_running(faulty));
    app.app.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_corrupt_checkpoint_fails_its_experiment_with_a_clear_message_and_nothing_else() {
    let _turn = TRAINING.lock().await;
    let app = TestApp::spawn_with(|c| c.start_workers = true).await;
    let store = app.store().clone();
    let broken = store
        .create_experiment(&NewExperiment {
            name: "broken".into(),
            env_id: "cartpole".into(),
            config_json: serde_json::to_string(&ExperimentConfig::default()).unwrap(),
        })
        .await
        .unwrap();
    // Valid metadata, weights that are not safetensors (a torn or tampered file).
    let meta = json!({"env_steps": 1536, "policy_version": 3, "reward_version": 0,
                      "h_version": 0, "iterations": 3});
    store
        .save_model(
            broken,
            ModelKind::Checkpoint,
            3,
            b"these bytes are not a policy",
            &meta.to_string(),
            2,
        )
        .await
        .unwrap();
    app.app.start_worker(broken);
    let s = &store;
    let error = eventually(
        "the experiment failed",
        Duration::from_secs(60),
        move || async move {
            match status_of(s, broken).await {
                (ExperimentStatus::Failed, error) => Some(error),
                _ => None,
            }
        },
    )
    .await
    .expect("a failed experiment says why");
    assert!(
        error.contains("cannot restore checkpoint version 3"),
        "{error}"
    );
    the_rest_still_runs(&app).await;
    let page = dashboard_page(&app, broken).await;
    assert!(page.contains("cannot restore checkpoint version 3"));
    app.app.shutdown().await.expect("clean shutdown");
}

#[tokio::test]
async fn a_full_disk_answers_507_storage_full_and_leaves_the_database_sound() {
    // Up to 400 labels: more than the default experiment's budget of 100.
    let app = TestApp::spawn_with(|c| c.default_experiment.total_labels = None).await;
    let mut trainers = Vec::new();
    for i in 0..10 {
        trainers.push(app.new_trainer(&format!("t{i}")).await);
    }
    let mut tasks = Vec::new();
    for _ in 0..40 {
        tasks.push(app.seed_pair_wanting(1.0, 2.0, 10).await);
    }
    let store = app.store();
    let cap = store.cap_database_pages(Some(0)).await.expect("cap");
    assert!(cap > 0);

    let app_ref = &app;
    let label = move |task: clicker::domain::TaskId, token: String| async move {
        app_ref
            .post_json(
                &format!("/api/v1/tasks/{}/label", task.0),
                Some(&token),
                &json!({"choice": "left"}),
            )
            .await
    };
    let mut stored = 0;
    let mut refused = None;
    'fill: for token in &trainers {
        for &task in &tasks {
            let response = label(task, token.clone()).await;
            match response.status() {
                StatusCode::CREATED => stored += 1,
                StatusCode::INSUFFICIENT_STORAGE => {
                    let body: Value = response.json().await.expect("a JSON error");
                    refused = Some((task, token.clone(), body));
                    break 'fill;
                }
                other => panic!("unexpected {other}: {:?}", response.text().await),
            }
        }
    }
    let (task, token, body) = refused.expect("the capped database filled up");
    eprintln!("{stored} labels stored before the database was full at {cap} pages");
    assert_eq!(body["error"]["code"], "storage_full", "{body}");
    let message = body["error"]["message"].as_str().unwrap();
    assert!(message.contains("storage is full"), "{message}");
    assert_eq!(store.integrity_check().await.unwrap(), "ok");
    assert_eq!(
        store.count_labels(DEFAULT).await.unwrap(),
        stored,
        "every acknowledged label is stored, the refused one is not"
    );
    // Reads still work while writes are refused.
    assert_eq!(app.get("/healthz", None).await.status(), StatusCode::OK);

    store.cap_database_pages(None).await.expect("lift the cap");
    assert_eq!(label(task, token).await.status(), StatusCode::CREATED);
    assert_eq!(store.count_labels(DEFAULT).await.unwrap(), stored + 1);
    assert_eq!(store.integrity_check().await.unwrap(), "ok");
}

/// Waits until `experiment`'s worker is inside the slow step injected for it.
async fn in_a_slow_step(experiment: ExperimentId, extra: Duration) {
    clicker::worker::inject_slow_step(experiment, extra);
    eventually(
        "the worker began its slow step",
        Duration::from_secs(60),
        move || async move { (!clicker::worker::slow_step_pending(experiment)).then_some(()) },
    )
    .await;
}

/// A server whose experiment `name` (of [`training_experiment`]) has its worker 3 s into a
/// step.
async fn a_worker_in_a_slow_step(name: &str) -> (TestApp, ExperimentId) {
    let app = TestApp::spawn_with(|c| c.start_workers = true).await;
    let id = app.experiment_configured(name, training_experiment()).await;
    let workers = &app.app.state.workers;
    eventually(
        "its worker runs",
        Duration::from_secs(60),
        move || async move { workers.is_running(id).then_some(()) },
    )
    .await;
    in_a_slow_step(id, Duration::from_secs(3)).await;
    (app, id)
}

/// A budget change waits for the worker's step to end; a client (or a proxy) that gives up
/// meanwhile left the worker stopped and the change unmade, under "running", for good.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_budget_change_given_up_by_its_client_is_still_made_and_the_worker_restarted() {
    let _turn = TRAINING.lock().await;
    let (app, id) = a_worker_in_a_slow_step("patched").await;
    let workers = &app.app.state.workers;
    let given_up = reqwest::Client::new()
        .patch(format!("{}/api/v1/experiments/{}", app.url, id.0))
        .bearer_auth(ADMIN_TOKEN)
        .json(&json!({"total_timesteps": 12_000_000}))
        .timeout(Duration::from_millis(300))
        .send()
        .await;
    assert!(given_up.is_err(), "the client gave up before the answer");
    let store = app.store();
    eventually(
        "the change made and a worker running again",
        Duration::from_secs(60),
        move || async move {
            let row = store.experiment(id).await.expect("query").expect("exists");
            let config: Value = serde_json::from_str(&row.config_json).expect("config");
            (config["total_timesteps"] == 12_000_000 && workers.is_running(id)).then_some(())
        },
    )
    .await;
    assert_eq!(
        status_of(store, id).await,
        (ExperimentStatus::Running, None)
    );
    app.app.shutdown().await.expect("clean shutdown");
}

/// SIGTERM while a pause waits for a worker's step: the shutdown waits for that worker too,
/// which checkpoints before the database closes (it used to find the pool closed, lose the
/// checkpoint and fail to mark itself failed).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_shutdown_while_a_pause_waits_for_the_worker_keeps_its_checkpoint() {
    let _turn = TRAINING.lock().await;
    let app = TestApp::spawn_with(|c| c.start_workers = true).await;
    let store = app.store().clone();
    let id = app
        .experiment_configured(
            "paused at shutdown",
            ExperimentConfig {
                checkpoint_every_iterations: 1_000,
                ..training_experiment()
            },
        )
        .await;
    let trainer = store
        .create_trainer("labeller", Role::Trainer, "labeller-hash")
        .await
        .unwrap();
    label_tasks(&store, trainer, id, 4).await;
    let s = &store;
    eventually(
        "two PPO updates",
        Duration::from_secs(240),
        move || async move {
            let row = s.experiment(id).await.expect("query").expect("exists");
            (row.policy_version >= 2).then_some(())
        },
    )
    .await;
    // Longer than the 8 s the server lets requests in flight finish in.
    in_a_slow_step(id, Duration::from_secs(10)).await;
    let pause = tokio::spawn({
        let http = reqwest::Client::new();
        let url = format!("{}/api/v1/experiments/{}/pause", app.url, id.0);
        async move { http.post(url).bearer_auth(ADMIN_TOKEN).send().await }
    });
    let paused = &store;
    eventually("the pause stored", Duration::from_secs(10), move || async move {
        (status_of(paused, id).await.0 == ExperimentStatus::Paused).then_some(())
    })
    .await;
    let data = app.app.state.config.data_dir.clone();
    // As SIGTERM stops the binary: requests drain while the workers stop.
    app.app
        .serve_until(std::future::ready(()))
        .await
        .expect("clean shutdown");
    let _ = pause.await;
    let store = Store::open(&data).await.expect("reopens");
    let row = store.experiment(id).await.unwrap().unwrap();
    let checkpoint = store
        .latest_model(id, ModelKind::Checkpoint)
        .await
        .unwrap()
        .expect("the stopping worker's checkpoint");
    let meta: Value = serde_json::from_str(&checkpoint.metrics_json).unwrap();
    assert_eq!(meta["env_steps"].as_i64(), Some(row.env_steps));
    assert_eq!(row.status, ExperimentStatus::Paused);
    store.close().await;
}

/// A budget raised while the worker's last step finishes the experiment: the worker writes
/// "finished" as it stops for the change, and the change reopens it as it would have
/// reopened an experiment finished before (it answered 200 and left it finished).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_budget_raised_as_the_worker_finishes_the_experiment_reopens_it() {
    let _turn = TRAINING.lock().await;
    let (app, id) = a_worker_in_a_slow_step("finishing").await;
    let workers = &app.app.state.workers;
    let patch = tokio::spawn({
        let http = reqwest::Client::new();
        let url = format!("{}/api/v1/experiments/{}", app.url, id.0);
        async move {
            http.patch(url)
                .bearer_auth(ADMIN_TOKEN)
                .json(&json!({"total_timesteps": 12_000_000}))
                .send()
                .await
        }
    });
    tokio::time::sleep(Duration::from_millis(500)).await;
    // What `finish` writes at the end of the step the change waits for.
    app.store()
        .set_experiment_status(id, ExperimentStatus::Finished, None)
        .await
        .unwrap();
    let answer = patch.await.unwrap().expect("an answer");
    assert_eq!(answer.status(), StatusCode::OK);
    let body: Value = answer.json().await.unwrap();
    assert_eq!(body["status"], "running", "{body}");
    assert!(workers.is_running(id));
    app.app.shutdown().await.expect("clean shutdown");
}
