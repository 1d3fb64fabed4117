//! The worker loop driven one step at a time against a real database: labels in, reward models and policies out, resume after restart.

mod common;

use clicker::config::ExperimentConfig;
use clicker::domain::{ExperimentId, TrainerId};
use clicker::learn::{Segment, Teacher};
use clicker::store::{NewLabel, Role, Store};
use clicker::worker::{ExperimentWorker, Outcome, WorkerContext, WorkerState, WorkerStatus};
use common::TestApp;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio::runtime::Handle;

const EXPERIMENT: ExperimentId = ExperimentId(1);

fn small_experiment() -> ExperimentConfig {
    ExperimentConfig {
        seed: 3,
        total_labels: Some(20),
        total_timesteps: Some(4096),
        first_fit_labels: Some(5),
        refit_every_labels: 5,
        eval_every_iterations: 2,
        eval_episodes: 2,
        final_eval_episodes: 3,
        checkpoint_every_iterations: 2,
        ..ExperimentConfig::default()
    }
}

/// Answers every task open to `trainer` as the oracle teacher would; returns how many.
fn label_open_tasks(rt: &Handle, store: &Store, trainer: TrainerId, rng: &mut ChaCha8Rng) -> usize {
    let mut answered = 0;
    while let Some(task) = rt
        .block_on(store.lease_next_task(trainer, Some(EXPERIMENT), &[], false, 60_000))
        .expect("lease")
    {
        let rewards = |id| -> Vec<f32> {
            let row = rt
                .block_on(store.segment(id))
                .expect("query")
                .expect("segment");
            let segment: Segment = serde_json::from_str(&row.data_json).expect("segment data");
            segment.true_rewards
        };
        let choice = Teacher::Oracle.choose(
            &rewards(task.left_segment_id),
            &rewards(task.right_segment_id),
            rng,
        );
        rt.block_on(store.insert_label(&NewLabel {
            task: task.id,
            trainer,
            choice,
            response_ms: Some(1),
            idempotency_key: None,
            playback: Default::default(),
        }))
        .expect("label stored");
        answered += 1;
    }
    answered
}

/// What a worker needs from the test server, and an oracle trainer to label with.
async fn worker_and_oracle(app: &TestApp) -> (WorkerContext, Store, TrainerId) {
    let ctx = WorkerContext {
        store: app.store().clone(),
        clips: app.app.state.clips.clone(),
        runtime: Handle::current(),
    };
    let store = app.store().clone();
    let trainer = store
        .create_trainer("oracle", Role::Trainer, "oracle-hash")
        .await
        .unwrap();
    (ctx, store, trainer)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_worker_queues_pairs_refits_and_trains_as_labels_arrive() {
    // Evaluated every iteration, so the last one's evaluation meets the final one.
    let app = TestApp::spawn_with(|c| {
        c.default_experiment = ExperimentConfig {
            eval_every_iterations: 1,
            ..small_experiment()
        }
    })
    .await;
    let (ctx, store, trainer) = worker_and_oracle(&app).await;
    let steps = tokio::task::spawn_blocking(move || {
        let rt = ctx.runtime.clone();
        let mut worker = ExperimentWorker::load(ctx, EXPERIMENT).expect("worker loads");
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for step in 0..2000 {
            if worker.run_once().expect("worker step") == Outcome::Finished {
                return step;
            }
            label_open_tasks(&rt, &store, trainer, &mut rng);
        }
        panic!("the worker never finished");
    })
    .await
    .unwrap();
    assert!(steps > 8, "finished suspiciously fast, in {steps} steps");

    let store = app.store();
    let experiment = store.experiment(EXPERIMENT).await.unwrap().unwrap();
    assert_eq!(
        experiment.status,
        clicker::store::ExperimentStatus::Finished
    );
    assert_eq!(store.count_labels(EXPERIMENT).await.unwrap(), 20);
    assert_eq!(
        store.count_tasks(EXPERIMENT).await.unwrap(),
        20,
        "no pair beyond the budget"
    );
    // A pool segment paired again is the row it got when first queued, not a copy.
    let mut db = {
        use sqlx::Connection;
        let path = app.app.state.config.data_dir.join("clicker.db");
        sqlx::SqliteConnection::connect(&format!("sqlite://{}?mode=ro", path.display()))
            .await
            .unwrap()
    };
    let rows: Vec<(i64, i64, i64, i64)> = sqlx::query_as(
        "SELECT env_seed, start_step, length, policy_version FROM segments WHERE experiment_id = 1",
    )
    .fetch_all(&mut db)
    .await
    .unwrap();
    let distinct: std::collections::HashSet<_> = rows.iter().collect();
    assert_eq!(
        distinct.len(),
        rows.len(),
        "copies among {} segment rows",
        rows.len()
    );
    assert!(experiment.env_steps >= 4096, "{}", experiment.env_steps);
    // 8 iterations of 512 steps, less the one or two that rolled out the initial policy for
    // the first pairs before any reward model existed.
    assert!(
        experiment.policy_version >= 6,
        "{}",
        experiment.policy_version
    );
    // First fit at 5 labels, then every 5: 5, 10, 15, 20.
    assert!(
        experiment.reward_model_version >= 4,
        "{}",
        experiment.reward_model_version
    );
    let final_return = store
        .latest_metric(EXPERIMENT, "final_mean_true_return")
        .await
        .unwrap();
    assert!(
        final_return.is_some_and(|m| m.value >= 1.0 && m.value <= 500.0),
        "{final_return:?}"
    );
    // One point per step on the true-return curve: the final evaluation takes the place
    // of the periodic one the last iteration made.
    let curve: Vec<(i64, f64)> = sqlx::query_as(
        "SELECT env_steps, value FROM metrics
         WHERE experiment_id = 1 AND name = 'mean_true_return' ORDER BY id",
    )
    .fetch_all(&mut db)
    .await
    .unwrap();
    let steps: std::collections::HashSet<i64> = curve.iter().map(|p| p.0).collect();
    assert_eq!(
        steps.len(),
        curve.len(),
        "two points at one step: {curve:?}"
    );
    assert_eq!(
        curve.last().map(|p| (p.0, p.1)),
        final_return.map(|m| (m.env_steps, m.value)),
        "the curve ends on the final evaluation"
    );
    for series in [
        "reward_accuracy",
        "reward_true_agreement",
        "rollout_predicted_return",
    ] {
        assert!(
            store
                .latest_metric(EXPERIMENT, series)
                .await
                .unwrap()
                .is_some(),
            "no {series} recorded"
        );
    }
    // Every queued clip was rendered into the cache.
    let segment = store
        .segment(clicker::domain::SegmentId(1))
        .await
        .unwrap()
        .unwrap();
    assert!(app
        .app
        .state
        .clips
        .read(&segment.clip_key, "png")
        .unwrap()
        .is_some());
}

/// Reopened by a raised label budget after PPO's budget is spent, an experiment finishes
/// again with the same policy: its final return is not evaluated and plotted once more.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_label_budget_raised_after_the_step_budget_is_spent_evaluates_the_policy_once() {
    let app = TestApp::spawn_with(|c| c.default_experiment = small_experiment()).await;
    let (ctx, store, trainer) = worker_and_oracle(&app).await;
    let run_to_the_end = |ctx: WorkerContext, store: Store| {
        tokio::task::spawn_blocking(move || {
            let rt = ctx.runtime.clone();
            let mut worker = ExperimentWorker::load(ctx, EXPERIMENT).expect("worker loads");
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            for _ in 0..2000 {
                if worker.run_once().expect("worker step") == Outcome::Finished {
                    return worker.learner().env_steps();
                }
                label_open_tasks(&rt, &store, trainer, &mut rng);
            }
            panic!("the worker never finished");
        })
    };
    let steps = run_to_the_end(ctx.clone(), store.clone()).await.unwrap();
    let row = store.experiment(EXPERIMENT).await.unwrap().unwrap();
    let mut config: ExperimentConfig = serde_json::from_str(&row.config_json).unwrap();
    config.total_labels = Some(25);
    let raised = serde_json::to_string(&config).unwrap();
    assert!(store
        .replace_experiment_config(EXPERIMENT, &row.config_json, &raised)
        .await
        .unwrap());
    store
        .set_experiment_status(EXPERIMENT, clicker::store::ExperimentStatus::Running, None)
        .await
        .unwrap();
    let steps_again = run_to_the_end(ctx, store.clone()).await.unwrap();
    assert_eq!(steps_again, steps, "PPO's budget was spent: no more steps");
    assert_eq!(store.count_labels(EXPERIMENT).await.unwrap(), 25);
    let finals = store
        .metric_series(EXPERIMENT, "final_mean_true_return", 100)
        .await
        .unwrap();
    assert_eq!(finals.len(), 1, "{finals:?}");
    let returns = store
        .metric_series(EXPERIMENT, "mean_true_return", 100)
        .await
        .unwrap();
    let at_the_end = returns
        .iter()
        .filter(|p| p.env_steps == steps as i64)
        .count();
    assert_eq!(at_the_end, 1, "{returns:?}");
}

/// A pause stored while the worker's last step runs stands: the step ends the loop as done
/// while paused (and says so), and the experiment finishes only when resumed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pause_stored_during_the_last_step_stands_and_the_experiment_finishes_when_resumed() {
    let app = TestApp::spawn_with(|c| c.default_experiment = small_experiment()).await;
    let (ctx, store, trainer) = worker_and_oracle(&app).await;
    let labels_store = store.clone();
    let (outcome, said, status_then) = tokio::task::spawn_blocking(move || {
        let rt = ctx.runtime.clone();
        let mut worker = ExperimentWorker::load(ctx, EXPERIMENT).expect("worker loads");
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        for _ in 0..2000 {
            // The pause lands while the step runs: the worker loop only reads it between
            // steps, as the thread's stop flag.
            if rt.block_on(labels_store.count_labels(EXPERIMENT)).unwrap() == 20 {
                rt.block_on(labels_store.set_experiment_status(
                    EXPERIMENT,
                    clicker::store::ExperimentStatus::Paused,
                    None,
                ))
                .unwrap();
            }
            let outcome = worker.run_once().expect("worker step");
            if !matches!(outcome, Outcome::Progressed | Outcome::WaitingForLabels) {
                let said = worker.status(outcome).message;
                let status = rt
                    .block_on(labels_store.experiment(EXPERIMENT))
                    .unwrap()
                    .unwrap()
                    .status;
                // Resumed, the next step finishes it.
                rt.block_on(labels_store.set_experiment_status(
                    EXPERIMENT,
                    clicker::store::ExperimentStatus::Running,
                    None,
                ))
                .unwrap();
                assert_eq!(worker.run_once().expect("worker step"), Outcome::Finished);
                return (outcome, said, status);
            }
            label_open_tasks(&rt, &labels_store, trainer, &mut rng);
        }
        panic!("the worker never got to the end");
    })
    .await
    .unwrap();
    assert_eq!(outcome, Outcome::DoneWhilePaused);
    assert_eq!(status_then, clicker::store::ExperimentStatus::Paused);
    assert!(said.contains("paused meanwhile"), "{said}");
    let row = store.experiment(EXPERIMENT).await.unwrap().unwrap();
    assert_eq!(row.status, clicker::store::ExperimentStatus::Finished);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_clip_that_cannot_be_cached_stops_neither_the_worker_nor_the_page_that_shows_it() {
    let app = TestApp::spawn_with(|c| c.default_experiment = small_experiment()).await;
    // Every clip write and read now fails (a full or broken disk, as the cache sees it).
    let clips = app.app.state.config.data_dir.join("clips");
    std::fs::remove_dir_all(&clips).expect("clips removed");
    std::fs::write(&clips, b"not a directory").expect("a file in its place");
    let (ctx, store, _) = worker_and_oracle(&app).await;
    let queued = tokio::task::spawn_blocking(move || {
        let rt = ctx.runtime.clone();
        let mut worker = ExperimentWorker::load(ctx, EXPERIMENT).expect("worker loads");
        for _ in 0..200 {
            worker
                .run_once()
                .expect("a worker step, though its clips cannot be cached");
            if rt
                .block_on(store.count_open_tasks(EXPERIMENT))
                .expect("count")
                > 0
            {
                return true;
            }
        }
        false
    })
    .await
    .expect("worker thread");
    assert!(queued, "no pair was queued");
    // The page's clip is drawn from the database for it, uncached.
    let trainer = app.new_trainer("t").await;
    let task: serde_json::Value = app.get_json("/api/v1/tasks/next", Some(&trainer)).await;
    let url = task["clips"][0]["url"].as_str().expect("a clip url");
    let clip = app.get(url, None).await;
    assert_eq!(clip.status(), reqwest::StatusCode::OK, "{url}");
    assert_eq!(
        clip.headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok()),
        Some("image/png")
    );
    assert!(clip.bytes().await.expect("bytes").starts_with(b"\x89PNG"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_worker_resumes_from_its_checkpoint() {
    let app = TestApp::spawn_with(|c| c.default_experiment = small_experiment()).await;
    let (ctx, store, trainer) = worker_and_oracle(&app).await;
    let (steps_before, reward_before) = tokio::task::spawn_blocking({
        let ctx = ctx.clone();
        move || {
            let rt = ctx.runtime.clone();
            let mut worker = ExperimentWorker::load(ctx, EXPERIMENT).expect("worker loads");
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            while worker.learner().policy_version() < 4 {
                worker.run_once().expect("worker step");
                label_open_tasks(&rt, &store, trainer, &mut rng);
            }
            worker.checkpoint().expect("checkpoint");
            (
                worker.learner().env_steps(),
                worker.learner().reward_version(),
            )
        }
    })
    .await
    .unwrap();
    assert!(steps_before > 0 && reward_before > 0);
    let resumed = tokio::task::spawn_blocking(move || {
        let worker = ExperimentWorker::load(ctx, EXPERIMENT).expect("worker reloads");
        (
            worker.learner().env_steps(),
            worker.learner().reward_version(),
        )
    })
    .await
    .unwrap();
    assert_eq!(resumed, (steps_before, reward_before));
}

/// Refits come more often than checkpoints: after a crash the newest reward model is
/// newer than the checkpoint's, and the worker resumes with it rather than with none.
#[tokio::test]
async fn a_worker_restarted_after_a_crash_keeps_the_reward_model_fitted_since_its_checkpoint() {
    let app = TestApp::spawn_with(|c| {
        c.default_experiment = ExperimentConfig {
            checkpoint_every_iterations: 1_000,
            ..small_experiment()
        }
    })
    .await;
    let (ctx, store, trainer) = worker_and_oracle(&app).await;
    let (steps_at_checkpoint, newest_reward, version_at_crash) = tokio::task::spawn_blocking({
        let ctx = ctx.clone();
        let store = store.clone();
        move || {
            let rt = ctx.runtime.clone();
            let mut worker = ExperimentWorker::load(ctx, EXPERIMENT).expect("worker loads");
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            while worker.learner().policy_version() < 2 {
                worker.run_once().expect("worker step");
                label_open_tasks(&rt, &store, trainer, &mut rng);
            }
            worker.checkpoint().expect("checkpoint");
            let steps = worker.learner().env_steps();
            let at_checkpoint = worker.learner().reward_version();
            let version_at_checkpoint = worker.learner().policy_version();
            while worker.learner().reward_version() == at_checkpoint
                || worker.learner().policy_version() < version_at_checkpoint + 2
            {
                worker.run_once().expect("worker step");
                label_open_tasks(&rt, &store, trainer, &mut rng);
            }
            // The crash: no checkpoint after that refit and those PPO updates.
            (
                steps,
                worker.learner().reward_version(),
                worker.learner().policy_version(),
            )
        }
    })
    .await
    .unwrap();
    let series = |name: &'static str| {
        let store = store.clone();
        async move {
            store
                .metric_series(EXPERIMENT, name, 10_000)
                .await
                .expect("series")
        }
    };
    assert!(
        series("rollout_true_return")
            .await
            .iter()
            .any(|p| p.env_steps > steps_at_checkpoint as i64),
        "the crash came after PPO updates the checkpoint does not have"
    );
    let refits_before = series("reward_val_accuracy").await.len();
    let resumed = tokio::task::spawn_blocking(move || {
        let worker = ExperimentWorker::load(ctx, EXPERIMENT).expect("worker reloads");
        (
            worker.learner().env_steps(),
            worker.learner().reward_version(),
            worker.learner().ensemble().is_some(),
            worker.learner().policy_version(),
        )
    })
    .await
    .unwrap();
    assert_eq!(
        resumed,
        (steps_at_checkpoint, newest_reward, true, version_at_crash),
        "the next policy is numbered past the versions the crash lost"
    );
    // The iterations done again would have drawn a second, different curve over the same
    // steps: their lost points are gone, the reward model's refits (which stand) are not.
    for name in ["rollout_true_return", "rollout_predicted_return"] {
        let points = series(name).await;
        assert!(
            points
                .iter()
                .all(|p| p.env_steps <= steps_at_checkpoint as i64),
            "{name}: {:?}",
            points.iter().map(|p| p.env_steps).collect::<Vec<_>>()
        );
    }
    assert_eq!(series("reward_val_accuracy").await.len(), refits_before);
}

/// The learning test: the worker, labelled synchronously by the oracle between its steps (so
/// the run is reproducible), takes CartPole from the random policy's ~20 to a balancing
/// policy with the benchmark's budget of 100 labels.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_worker_learns_to_balance_the_pole_from_100_oracle_labels() {
    let seed: u64 = std::env::var("CLICKER_TEST_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let app = TestApp::spawn_with(|c| {
        c.default_experiment = ExperimentConfig {
            seed,
            total_labels: Some(100),
            total_timesteps: std::env::var("CLICKER_TEST_STEPS")
                .ok()
                .and_then(|s| s.parse().ok()),
            eval_every_iterations: 1_000_000,
            ..ExperimentConfig::default()
        }
    })
    .await;
    let (ctx, store, trainer) = worker_and_oracle(&app).await;
    let random_policy = tokio::task::spawn_blocking(move || {
        let rt = ctx.runtime.clone();
        let mut worker = ExperimentWorker::load(ctx, EXPERIMENT).expect("worker loads");
        let before = worker
            .learner()
            .evaluate(20, 1_000_003 + seed)
            .expect("evaluates")
            .mean_return;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        loop {
            if worker.run_once().expect("worker step") == Outcome::Finished {
                return before;
            }
            label_open_tasks(&rt, &store, trainer, &mut rng);
        }
    })
    .await
    .unwrap();
    let store = app.store();
    let learnt = store
        .latest_metric(EXPERIMENT, "final_mean_true_return")
        .await
        .unwrap()
        .expect("a final evaluation")
        .value;
    eprintln!("seed {seed}: random policy {random_policy:.1}, after 100 labels {learnt:.1}");
    assert!(
        random_policy < 60.0,
        "the untrained policy already balances: {random_policy}"
    );
    assert!(
        learnt >= 400.0,
        "after 100 labels the policy only reaches {learnt}"
    );
    assert_eq!(store.count_labels(EXPERIMENT).await.unwrap(), 100);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_worker_makes_gold_from_pairs_whose_true_returns_differ_widely() {
    let app = TestApp::spawn_with(|c| {
        c.default_experiment = ExperimentConfig {
            gold_rate: 0.2,
            ..small_experiment()
        }
    })
    .await;
    let (ctx, store, _) = worker_and_oracle(&app).await;
    tokio::task::spawn_blocking({
        let store = store.clone();
        move || {
            let rt = ctx.runtime.clone();
            let mut worker = ExperimentWorker::load(ctx, EXPERIMENT).expect("worker loads");
            for _ in 0..50 {
                worker.run_once().expect("worker step");
                if rt.block_on(store.count_gold_tasks(EXPERIMENT)).unwrap() > 0 {
                    return;
                }
            }
            panic!("no gold task after 50 steps");
        }
    })
    .await
    .unwrap();
    // 20 labels at 20 % gold: ceil(4) + 2 = 6 gold tasks wanted.
    let gold = store.count_gold_tasks(EXPERIMENT).await.unwrap();
    assert!((1..=6).contains(&gold), "{gold} gold tasks");
    let segments = store.sample_segments(EXPERIMENT, 400).await.unwrap();
    let (lo, hi) = segments
        .iter()
        .map(|s| s.true_return.expect("a simulated segment's true return"))
        .fold((f64::MAX, f64::MIN), |(lo, hi), r| (lo.min(r), hi.max(r)));
    for id in 1..=store.count_tasks(EXPERIMENT).await.unwrap() {
        let task = clicker::domain::TaskId(id);
        let Some(answer) = store.gold_answer(task).await.unwrap() else {
            continue;
        };
        let truth = store.task_truth(task).await.unwrap().unwrap();
        let (left, right) = (truth.left_return.unwrap(), truth.right_return.unwrap());
        let better = if left > right {
            clicker::domain::Choice::Left
        } else {
            clicker::domain::Choice::Right
        };
        assert_eq!(answer, better, "gold answers follow the true return");
        let gap = (left - right).abs();
        assert!(
            gap >= 0.5 * (hi - lo) - 1e-9,
            "gap {gap} of range {}",
            hi - lo
        );
    }
    assert_eq!(
        store.count_open_tasks(EXPERIMENT).await.unwrap(),
        store.count_tasks(EXPERIMENT).await.unwrap() - gold,
        "gold is not counted as queue depth"
    );
}

/// Presses a simulated evaluative teacher gives on the newest clip `trainer` has not
/// watched (good when the cart pushes the way the pole leans), stored as the API would;
/// returns how many, or `None` when no clip is ready.
fn press_next_clip(
    rt: &Handle,
    store: &Store,
    trainer: TrainerId,
    rng: &mut ChaCha8Rng,
    limit: usize,
) -> Option<usize> {
    use clicker::learn::evaluative::EvaluativeTeacher;
    let clip = rt
        .block_on(store.next_watch_clip(EXPERIMENT, trainer, 3))
        .expect("query")?;
    let mut steps: Vec<(Vec<f32>, Vec<f32>)> = Vec::new();
    for id in &clip.segment_ids {
        let row = rt.block_on(store.segment(*id)).unwrap().unwrap();
        let seg: Segment = serde_json::from_str(&row.data_json).unwrap();
        steps.extend(seg.observations.into_iter().zip(seg.actions));
    }
    let teacher = EvaluativeTeacher::default();
    let presses = teacher.watch(
        clip.frames as usize,
        clip.fps as f32,
        |f| {
            let (obs, action) = &steps[f];
            let expert = if obs[2] + 0.5 * obs[3] > 0.0 {
                1.0
            } else {
                0.0
            };
            action[0] == expert
        },
        rng,
    );
    let batch: Vec<clicker::store::NewPress> = presses
        .iter()
        .take(limit)
        .enumerate()
        .map(|(i, p)| clicker::store::NewPress {
            frame: p.frame as i64,
            word: if p.value > 0.0 { "good" } else { "bad" }.into(),
            value: p.value as f64,
            display_fps: clip.fps,
            client_at_ms: None,
            client_event_id: format!("c{}-{i}", clip.id.0),
            after_clip: None,
        })
        .collect();
    rt.block_on(store.insert_presses(EXPERIMENT, clip.id, trainer, &batch, Some(clip.frames)))
        .expect("presses stored");
    Some(batch.len())
}

fn evaluative_experiment(rule: clicker::config::Combination) -> ExperimentConfig {
    use clicker::config::{EvaluativeConfig, FeedbackMode, SilenceModel};
    ExperimentConfig {
        feedback: FeedbackMode::Evaluative,
        total_labels: Some(60),
        evaluative: EvaluativeConfig {
            combination: rule,
            watch_seconds: 3.0,
            refit_every_presses: 10,
            silence: SilenceModel::Sabl,
            ..EvaluativeConfig::default()
        },
        ..small_experiment()
    }
}

/// A test app whose default experiment is [`evaluative_experiment`] with TAMER alone, its
/// evaluative settings changed by `tweak`.
async fn tamer_app(tweak: impl FnOnce(&mut clicker::config::EvaluativeConfig)) -> TestApp {
    let mut config =
        evaluative_experiment(clicker::config::Combination::Tamer { temperature: 0.0 });
    tweak(&mut config.evaluative);
    TestApp::spawn_with(|c| c.default_experiment = config).await
}

/// Drives the worker until it finishes, pressing on each clip; returns the worker steps
/// and what the worker said it was doing after each.
fn run_with_presses(
    ctx: WorkerContext,
    store: Store,
    trainer: TrainerId,
) -> (usize, Vec<WorkerStatus>) {
    let rt = ctx.runtime.clone();
    let mut worker = ExperimentWorker::load(ctx, EXPERIMENT).expect("worker loads");
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut given = 0;
    let mut said = Vec::new();
    for step in 0..3000 {
        let outcome = worker.run_once().expect("worker step");
        said.push(worker.status(outcome));
        if outcome == Outcome::Finished {
            return (step, said);
        }
        if given < 60 {
            given += press_next_clip(&rt, &store, trainer, &mut rng, 60 - given).unwrap_or(0);
        }
    }
    panic!("the worker never finished ({given} presses given)");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn presses_refit_h_which_shapes_ppo_and_survives_a_restart() {
    let app = TestApp::spawn_with(|c| {
        c.default_experiment = evaluative_experiment(clicker::config::Combination::RewardShaping)
    })
    .await;
    let (ctx, store, trainer) = worker_and_oracle(&app).await;
    let ctx2 = ctx.clone();
    let (steps, said) = tokio::task::spawn_blocking(move || run_with_presses(ctx, store, trainer))
        .await
        .unwrap();
    assert!(steps > 4, "finished suspiciously fast, in {steps} steps");
    // Presses, not labels, are what it waits for; PPO trains once Ĥ is first fit.
    let said_first = |state: WorkerState| said.iter().position(|s| s.state == state);
    let waited = said_first(WorkerState::WaitingForPresses).expect("waited for presses");
    assert_eq!(
        said[waited].message,
        "waiting for the first presses: Ĥ is first fit once 10 are in, and 0 are"
    );
    // Each clip's presses let PPO take a step, after which it waits for the next ones.
    assert!(
        said.iter()
            .any(|s| s.state == WorkerState::WaitingForPresses
                && s.message
                    .starts_with("PPO waits for presses: the label schedule wants ")
                && s.message.ends_with(" are in (60 in all)")),
        "{said:?}"
    );
    assert_eq!(
        said.last().map(|s| s.message.as_str()),
        Some("finished: all the presses wanted are in")
    );
    assert!(
        said_first(WorkerState::WaitingForLabels).is_none(),
        "{said:?}"
    );
    let store = app.store();
    let experiment = store.experiment(EXPERIMENT).await.unwrap().unwrap();
    assert_eq!(
        experiment.status,
        clicker::store::ExperimentStatus::Finished
    );
    assert_eq!(store.count_presses(EXPERIMENT).await.unwrap(), 60);
    assert_eq!(
        store.count_tasks(EXPERIMENT).await.unwrap(),
        0,
        "no pairs asked for"
    );
    assert!(experiment.env_steps >= 4096, "{}", experiment.env_steps);
    // Ĥ refit every 10 presses, versioned like the reward model.
    let h = store
        .latest_model(EXPERIMENT, clicker::store::ModelKind::Feedback)
        .await
        .unwrap()
        .expect("Ĥ saved");
    assert!(h.version >= 5, "{}", h.version);
    for series in [
        "h_train_loss",
        "reward_part_evaluative",
        "reward_part_preferences",
        "beta",
    ] {
        assert!(
            store
                .latest_metric(EXPERIMENT, series)
                .await
                .unwrap()
                .is_some(),
            "no {series} recorded"
        );
    }
    // Later clips were played by a policy trained with Ĥ.
    assert!(
        store
            .latest_h_version(EXPERIMENT)
            .await
            .unwrap()
            .unwrap_or(0)
            >= 1
    );
    // A restarted worker picks Ĥ up from the checkpoint with the version it was saved at.
    let resumed = tokio::task::spawn_blocking(move || {
        ExperimentWorker::load(ctx2, EXPERIMENT)
            .expect("resumes")
            .learner()
            .h_version()
    })
    .await
    .unwrap();
    assert!(resumed >= 1, "{resumed}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tamer_alone_trains_no_policy_and_finishes_when_the_presses_are_in() {
    let app = TestApp::spawn_with(|c| {
        let mut config =
            evaluative_experiment(clicker::config::Combination::Tamer { temperature: 0.0 });
        // No PPO iterations pace TAMER's evaluations; the presses do.
        config.eval_every_iterations = 1000;
        config.evaluative.eval_every_presses = 20;
        c.default_experiment = config;
    })
    .await;
    let (ctx, store, trainer) = worker_and_oracle(&app).await;
    let (_, said) = tokio::task::spawn_blocking(move || run_with_presses(ctx, store, trainer))
        .await
        .unwrap();
    // Acting on Ĥ all along, as the presses come, then finished.
    assert!(
        said.iter().any(|s| s.state == WorkerState::ActingOnH
            && s.message.starts_with("the agent acts on Ĥ v")
            && s.message.ends_with(" of 60 presses are in")),
        "{said:?}"
    );
    assert_eq!(said.last().map(|s| s.state), Some(WorkerState::Finished));
    assert!(
        said.iter()
            .all(|s| matches!(s.state, WorkerState::ActingOnH | WorkerState::Finished)),
        "{said:?}"
    );
    let store = app.store();
    let experiment = store.experiment(EXPERIMENT).await.unwrap().unwrap();
    assert_eq!(
        experiment.status,
        clicker::store::ExperimentStatus::Finished
    );
    assert_eq!(
        experiment.policy_version, 0,
        "TAMER alone never updates PPO"
    );
    assert!(store
        .latest_metric(EXPERIMENT, "final_mean_true_return")
        .await
        .unwrap()
        .is_some());
    // The agent acts only in the watched clips: their steps are its environment steps, and
    // Ĥ's first refit and the first past every 20 presses evaluate it, so the dashboard's
    // true-return curve follows it while the 60 presses come, not only once they are in.
    let returns = store
        .metric_series(EXPERIMENT, "mean_true_return", 100)
        .await
        .unwrap();
    let before_the_end = &returns[..returns.len().saturating_sub(1)];
    assert!(
        (3..=4).contains(&before_the_end.len()),
        "evaluated {} times before the end",
        before_the_end.len()
    );
    // The final evaluation may share the last one's steps: once the presses are in, no
    // clip is made (nobody would be handed it), so the agent takes no step in between.
    let steps: Vec<i64> = returns.iter().map(|p| p.env_steps).collect();
    assert!(
        before_the_end
            .windows(2)
            .all(|w| w[0].env_steps < w[1].env_steps)
            && steps[0] > 0
            && steps[steps.len() - 1] >= steps[steps.len() - 2],
        "evaluations at {steps:?}"
    );
    assert_eq!(experiment.env_steps, steps[steps.len() - 1]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_presses_first_pairs_and_ppo_wait_until_the_presses_taught_the_policy() {
    use clicker::config::{Combination, EvaluativeConfig, FeedbackMode};
    const FIRST: usize = 30;
    let app = TestApp::spawn_with(|c| {
        c.default_experiment = ExperimentConfig {
            feedback: FeedbackMode::Both,
            evaluative: EvaluativeConfig {
                combination: Combination::RewardShaping,
                watch_seconds: 3.0,
                refit_every_presses: 10,
                presses_first: Some(FIRST),
                ..EvaluativeConfig::default()
            },
            ..small_experiment()
        }
    })
    .await;
    let (ctx, store, trainer) = worker_and_oracle(&app).await;
    let check = store.clone();
    let before_pairs = tokio::task::spawn_blocking(move || {
        let rt = ctx.runtime.clone();
        let mut worker = ExperimentWorker::load(ctx, EXPERIMENT).expect("worker loads");
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut given = 0;
        let mut before_pairs = None;
        for _ in 0..3000 {
            let outcome = worker.run_once().expect("worker step");
            if outcome == Outcome::Finished {
                return before_pairs.expect("pairs were asked");
            }
            let tasks = rt.block_on(check.count_tasks(EXPERIMENT)).unwrap();
            if given < FIRST {
                // Nothing but watching until the presses that come first are in.
                assert_eq!(tasks, 0, "a pair was queued after {given} presses");
                assert_eq!(worker.learner().env_steps(), 0, "PPO trained early");
                let status = worker.status(outcome);
                assert_eq!(status.state, WorkerState::ActingOnH);
                assert_eq!(
                    status.message,
                    format!("presses come first: {given} of {FIRST} are in; the agent acts on Ĥ, pairs and PPO wait")
                );
                given +=
                    press_next_clip(&rt, &check, trainer, &mut rng, FIRST - given).unwrap_or(0);
            } else {
                if tasks > 0 && before_pairs.is_none() {
                    before_pairs = Some(worker.learner().env_steps());
                }
                label_open_tasks(&rt, &check, trainer, &mut rng);
            }
        }
        panic!("the worker never finished ({given} presses given)");
    })
    .await
    .unwrap();
    let experiment = store.experiment(EXPERIMENT).await.unwrap().unwrap();
    assert_eq!(
        experiment.status,
        clicker::store::ExperimentStatus::Finished
    );
    assert_eq!(store.count_presses(EXPERIMENT).await.unwrap(), FIRST as i64);
    assert_eq!(store.count_labels(EXPERIMENT).await.unwrap(), 20);
    assert!(experiment.env_steps >= 4096, "{}", experiment.env_steps);
    // PPO's first steps came after the cloning, which matched Ĥ on the credited states.
    assert!(before_pairs < 4096, "{before_pairs}");
    let agreement = store
        .latest_metric(EXPERIMENT, "distilled_agreement")
        .await
        .unwrap()
        .expect("the cloning was recorded");
    assert!(agreement.value > 0.9, "{}", agreement.value);
    // The dashboard says the presses came first and how well PPO was cloned.
    let session = app.admin_session().await;
    let page = app
        .get_page("/admin/experiments/1", Some(&session.cookie))
        .await;
    let html = page.text().await.unwrap();
    assert!(
        html.contains("<dt>Presses first</dt>")
            && html.contains("30 presses came first; PPO then started from Ĥ"),
        "{html}"
    );
}

#[tokio::test]
async fn presses_first_is_refused_for_one_kind_of_feedback_and_for_continuous_actions() {
    use clicker::config::{EvaluativeConfig, FeedbackMode};
    let mut config = ExperimentConfig {
        feedback: FeedbackMode::Evaluative,
        evaluative: EvaluativeConfig {
            presses_first: Some(10),
            ..EvaluativeConfig::default()
        },
        ..ExperimentConfig::default()
    };
    assert!(config.validate().unwrap_err().contains("presses_first"));
    config.feedback = FeedbackMode::Both;
    assert!(config.validate().is_ok());
    assert!(clicker::worker::learner_config("cartpole", &config).is_ok());
    let error = clicker::worker::learner_config("pendulum", &config).unwrap_err();
    assert!(error.contains("discrete"), "{error}");
    config.evaluative.presses_first = Some(0);
    assert!(config.validate().unwrap_err().contains("1-100000"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_press_as_a_clip_begins_credits_the_end_of_the_clip_the_trainer_saw_before_it() {
    use clicker::config::{CreditShape, SilenceModel};
    use clicker::domain::WatchClipId;
    let app = tamer_app(|e| {
        e.refit_every_presses = 1;
        e.silence = SilenceModel::Ignore;
        // Uniform credit, 4.0-0.2 s before the press (cartpole's gamma also credits the
        // frame on screen at a slow rate).
        e.credit_shape = Some(CreditShape::Uniform);
    })
    .await;
    let (ctx, store, trainer) = worker_and_oracle(&app).await;
    tokio::task::spawn_blocking(move || {
        let rt = ctx.runtime.clone();
        let mut worker = ExperimentWorker::load(ctx, EXPERIMENT).expect("worker loads");
        let (first, second) = (WatchClipId(1), WatchClipId(2));
        for _ in 0..100 {
            if rt.block_on(store.watch_clip(second)).unwrap().is_some() {
                break;
            }
            // Once the first clip is being watched, the worker makes the second.
            if rt.block_on(store.watch_clip(first)).unwrap().is_some() {
                rt.block_on(store.insert_presses(EXPERIMENT, first, trainer, &[], Some(1)))
                    .unwrap();
            }
            worker.run_once().expect("worker step");
        }
        let clip = rt
            .block_on(store.watch_clip(second))
            .unwrap()
            .expect("two clips made");
        let press = |id: &str, after_clip| clicker::store::NewPress {
            frame: 0,
            word: "good".into(),
            value: 1.0,
            display_fps: clip.fps,
            client_at_ms: None,
            client_event_id: id.into(),
            after_clip,
        };
        let h_model = || {
            rt.block_on(store.latest_model(EXPERIMENT, clicker::store::ModelKind::Feedback))
                .unwrap()
        };
        // On its own clip, a press on the first frame has nothing shown before it.
        rt.block_on(store.insert_presses(EXPERIMENT, second, trainer, &[press("a", None)], None))
            .unwrap();
        for _ in 0..5 {
            worker.run_once().expect("worker step");
        }
        assert!(
            h_model().is_none(),
            "a press with nothing before it was credited"
        );
        // Seen right after the first clip played to its end, it credits that clip's last steps.
        rt.block_on(store.insert_presses(
            EXPERIMENT,
            second,
            trainer,
            &[press("b", Some(first))],
            None,
        ))
        .unwrap();
        for _ in 0..20 {
            if h_model().is_some() {
                break;
            }
            worker.run_once().expect("worker step");
        }
        let h = h_model().expect("Ĥ fitted on the press's credit");
        let metrics: serde_json::Value = serde_json::from_str(&h.metrics_json).unwrap();
        let samples = metrics["samples"].as_u64().unwrap();
        // The window, 4.0-0.2 s before the press, lies in the first clip: at most 4 s of it.
        let most = (4.0 * clip.fps).ceil() as u64 * clip.steps_per_frame as u64;
        assert!((1..=most).contains(&samples), "{samples} steps credited");
    })
    .await
    .unwrap();
}

/// Watches `clips` clips as a person would: takes the next, reports its first frame watched
/// (the page's first report, within a second), lets the worker run while it plays, then
/// reports it watched to its end. Returns each clip's (id, first step, steps) in turn.
fn watch_at_a_persons_pace(
    ctx: WorkerContext,
    store: &Store,
    trainer: TrainerId,
    clips: usize,
) -> Vec<(i64, usize, usize)> {
    let rt = ctx.runtime.clone();
    let mut worker = ExperimentWorker::load(ctx, EXPERIMENT).expect("worker loads");
    let config: ExperimentConfig = {
        let row = rt.block_on(store.experiment(EXPERIMENT)).unwrap().unwrap();
        serde_json::from_str(&row.config_json).unwrap()
    };
    let lag = config.evaluative.watch_lag(config.is_tamer_alone());
    let mut seen = Vec::new();
    while seen.len() < clips {
        let mut next = None;
        for _ in 0..50 {
            next = rt
                .block_on(store.next_watch_clip(EXPERIMENT, trainer, lag))
                .unwrap();
            if next.is_some() {
                break;
            }
            worker.run_once().expect("worker step");
        }
        let clip = next.expect("a clip to watch");
        rt.block_on(store.insert_presses(EXPERIMENT, clip.id, trainer, &[], Some(1)))
            .unwrap();
        // While it plays, the worker stocks what comes after it.
        for _ in 0..4 {
            worker.run_once().expect("worker step");
        }
        rt.block_on(store.insert_presses(EXPERIMENT, clip.id, trainer, &[], Some(clip.frames)))
            .unwrap();
        let segments: Vec<Segment> = clip
            .segment_ids
            .iter()
            .map(|id| {
                let row = rt.block_on(store.segment(*id)).unwrap().unwrap();
                serde_json::from_str(&row.data_json).unwrap()
            })
            .collect();
        let steps = segments.iter().map(Segment::len).sum();
        seen.push((clip.id.0, segments[0].start_step, steps));
    }
    seen
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn at_a_persons_pace_a_trainer_sees_every_clip_of_the_watched_episode_in_turn() {
    use clicker::config::Combination;
    for (rule, stock) in [
        (Combination::Tamer { temperature: 0.0 }, 1),
        (Combination::RewardShaping, 2),
    ] {
        let app = TestApp::spawn_with(|c| c.default_experiment = evaluative_experiment(rule)).await;
        let (ctx, store, trainer) = worker_and_oracle(&app).await;
        let watcher = store.clone();
        let seen =
            tokio::task::spawn_blocking(move || watch_at_a_persons_pace(ctx, &watcher, trainer, 5))
                .await
                .unwrap();
        // Each clip is the one made right after the one before it, and goes on from where
        // that one stopped (or from the start of an episode that began during it).
        for pair in seen.windows(2) {
            let ((a, a_start, a_steps), (b, b_start, _)) = (pair[0], pair[1]);
            assert_eq!(b, a + 1, "{rule:?}: clip {a}, then {b}: {seen:?}");
            assert!(
                b_start == a_start + a_steps || b_start < a_steps,
                "{rule:?}: {seen:?}"
            );
        }
        // The worker keeps the stock for the acting policy: one clip while the agent acts on
        // Ĥ (each made once the one before it nears its end: at once for these 3 s clips,
        // shorter than the lead), two while PPO's policy acts.
        let made = store.count_watch_clips(EXPERIMENT).await.unwrap();
        assert_eq!(made, seen[4].0 + stock as i64, "{rule:?}: {seen:?}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn while_the_agent_acts_on_h_the_next_clip_waits_for_the_presses_on_the_one_on_screen() {
    let app = tamer_app(|e| {
        // Longer than the lead (a few seconds), so the clip on screen can be early or late.
        e.watch_seconds = 12.0;
        // More than the presses below: the refit is the one before the next clip.
        e.refit_every_presses = 50;
    })
    .await;
    let (ctx, store, trainer) = worker_and_oracle(&app).await;
    tokio::task::spawn_blocking(move || {
        let rt = ctx.runtime.clone();
        let mut worker = ExperimentWorker::load(ctx, EXPERIMENT).expect("worker loads");
        let made = || rt.block_on(store.count_watch_clips(EXPERIMENT)).unwrap();
        let next = || {
            rt.block_on(store.next_watch_clip(EXPERIMENT, trainer, 2))
                .unwrap()
        };
        for _ in 0..50 {
            if made() > 0 {
                break;
            }
            worker.run_once().expect("worker step");
        }
        let first = next().expect("a first clip");
        // The page's first report: nearly all of the clip is still to play.
        rt.block_on(store.insert_presses(EXPERIMENT, first.id, trainer, &[], Some(1)))
            .unwrap();
        for _ in 0..4 {
            worker.run_once().expect("worker step");
        }
        assert_eq!(
            made(),
            1,
            "the next clip was made as the first began to play"
        );
        // Presses on its middle, then a report a second before its end.
        let half = first.frames / 2;
        let presses: Vec<clicker::store::NewPress> = (0..6)
            .map(|i| clicker::store::NewPress {
                frame: half + i,
                word: if i % 2 == 0 { "good" } else { "bad" }.into(),
                value: if i % 2 == 0 { 1.0 } else { -1.0 },
                display_fps: first.fps,
                client_at_ms: None,
                client_event_id: format!("p{i}"),
                after_clip: None,
            })
            .collect();
        let near_end = first.frames - first.fps.ceil() as i64;
        rt.block_on(store.insert_presses(EXPERIMENT, first.id, trainer, &presses, Some(near_end)))
            .unwrap();
        for _ in 0..4 {
            worker.run_once().expect("worker step");
        }
        assert_eq!(made(), 2, "no clip made as the first neared its end");
        // The clip after it acts on Ĥ refit with the presses on the first.
        rt.block_on(store.insert_presses(EXPERIMENT, first.id, trainer, &[], Some(first.frames)))
            .unwrap();
        let second = next().expect("the second clip");
        assert_eq!(second.id.0, first.id.0 + 1);
        assert_eq!(first.h_version, 0);
        assert!(
            second.h_version >= 1,
            "the second clip acts on Ĥ version {}",
            second.h_version
        );
    })
    .await
    .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_worker_says_what_it_does_and_what_it_waits_for_at_each_step() {
    let app = TestApp::spawn_with(|c| c.default_experiment = small_experiment()).await;
    let (ctx, store, trainer) = worker_and_oracle(&app).await;
    let seen = tokio::task::spawn_blocking(move || {
        let rt = ctx.runtime.clone();
        let mut worker = ExperimentWorker::load(ctx, EXPERIMENT).expect("worker loads");
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut seen: Vec<(WorkerState, String)> = Vec::new();
        let step = |worker: &mut ExperimentWorker, seen: &mut Vec<_>| {
            let outcome = worker.run_once().expect("worker step");
            let status = worker.status(outcome);
            seen.push((status.state, status.message));
            outcome
        };
        // Nobody labels: the initial policy is rolled out, then the worker waits.
        while step(&mut worker, &mut seen) == Outcome::Progressed {}
        assert!(seen.len() < 50, "never waited: {seen:?}");
        // Labels only as far as the first fit, then none: PPO trains, then waits for more.
        label_open_tasks(&rt, &store, trainer, &mut rng);
        for _ in 0..200 {
            if step(&mut worker, &mut seen) == Outcome::WaitingForLabels {
                break;
            }
        }
        // Then every label, to the end.
        for _ in 0..2000 {
            if step(&mut worker, &mut seen) == Outcome::Finished {
                return seen;
            }
            label_open_tasks(&rt, &store, trainer, &mut rng);
        }
        panic!("the worker never finished: {seen:?}");
    })
    .await
    .unwrap();
    let first = |state: WorkerState| {
        seen.iter()
            .position(|(s, _)| *s == state)
            .unwrap_or_else(|| panic!("never {state:?}: {seen:?}"))
    };
    assert!(
        seen[0].1.starts_with("rolling out the initial policy"),
        "{seen:?}"
    );
    let waiting_first = first(WorkerState::WaitingForLabels);
    assert!(
        seen[waiting_first].1
            == "waiting for the first labels: the reward model is first fit once 5 are in (\"can't tell\" aside), and 0 are",
        "{seen:?}"
    );
    let training = first(WorkerState::Training);
    assert!(training > waiting_first, "{seen:?}");
    assert!(
        seen[training].1.starts_with("training PPO: ")
            && seen[training].1.ends_with(" of 4,096 env steps"),
        "{seen:?}"
    );
    // The schedule asks for more labels than the first few before PPO's budget is spent.
    assert!(
        seen.iter().any(|(s, m)| *s == WorkerState::WaitingForLabels
            && m.starts_with("PPO waits for labels: the label schedule wants ")
            && m.ends_with(" are in (20 in all)")),
        "{seen:?}"
    );
    assert_eq!(
        seen.last().map(|(s, _)| *s),
        Some(WorkerState::Finished),
        "{seen:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_worker_says_how_far_it_is_in_crediting_the_presses_stored() {
    use clicker::config::{EvaluativeConfig, FeedbackMode};
    use clicker::store::NewPress;
    use std::sync::Mutex;
    let app = TestApp::spawn_with(|c| {
        c.default_experiment = ExperimentConfig {
            feedback: FeedbackMode::Evaluative,
            total_labels: Some(100_000),
            evaluative: EvaluativeConfig::default(),
            ..small_experiment()
        }
    })
    .await;
    let (ctx, store, trainer) = worker_and_oracle(&app).await;
    let (clip, frames) = app.seed_watch_clip(EXPERIMENT, 3, 10.0).await;
    // 12,000 presses, more than the 5,000 a step credits.
    let presses: Vec<NewPress> = (0..12_000)
        .map(|i| NewPress {
            frame: i % frames,
            word: if i % 2 == 0 { "good" } else { "bad" }.into(),
            value: if i % 2 == 0 { 1.0 } else { -1.0 },
            display_fps: 10.0,
            client_at_ms: None,
            client_event_id: format!("p{i}"),
            after_clip: None,
        })
        .collect();
    store
        .insert_presses(EXPERIMENT, clip, trainer, &presses, Some(frames))
        .await
        .unwrap();
    let reports = tokio::task::spawn_blocking(move || {
        let reports = Mutex::new(Vec::new());
        let report = |s: WorkerStatus| reports.lock().unwrap().push(s);
        ExperimentWorker::load_reporting(ctx, EXPERIMENT, &report).expect("worker loads");
        reports.into_inner().unwrap()
    })
    .await
    .unwrap();
    let said: Vec<(WorkerState, &str)> = reports
        .iter()
        .map(|s| (s.state, s.message.as_str()))
        .collect();
    assert_eq!(
        said,
        [
            (
                WorkerState::Starting,
                "starting: crediting the presses stored so far (5,000 of 12,000)"
            ),
            (
                WorkerState::Starting,
                "starting: crediting the presses stored so far (10,000 of 12,000)"
            ),
        ]
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_study_of_many_labels_rolls_out_a_full_pool_once_and_then_waits_for_labels() {
    // A quarter of 4,000 labels come first: twice that is more segments than the pool
    // keeps (400), which once kept the worker rolling out for ever.
    let app = TestApp::spawn_with(|c| {
        c.default_experiment = ExperimentConfig {
            total_labels: Some(4000),
            total_timesteps: Some(200_000),
            ..small_experiment()
        }
    })
    .await;
    let (ctx, _store, _trainer) = worker_and_oracle(&app).await;
    let (steps, status, env_steps) = tokio::task::spawn_blocking(move || {
        let mut worker = ExperimentWorker::load(ctx, EXPERIMENT).expect("worker loads");
        let mut steps = 0;
        loop {
            let outcome = worker.run_once().expect("worker step");
            steps += 1;
            if outcome != Outcome::Progressed || steps > 1000 {
                return (steps, worker.status(outcome), worker.env_steps());
            }
        }
    })
    .await
    .unwrap();
    assert_eq!(status.state, WorkerState::WaitingForLabels, "{status:?}");
    assert!(
        status.message.starts_with("waiting for the first labels"),
        "{status:?}"
    );
    assert!(steps < 1000, "never waited");
    // At most the pool's 400 segments of 50 steps (plus the last iteration's rest).
    assert!(
        env_steps <= 400 * 50 + 2048,
        "{env_steps} env steps rolled out"
    );
}
