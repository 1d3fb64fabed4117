//! The load benchmark as a test: many trainers labelling (or pressing on /watch clips) at once through the real server while the worker trains; nothing lost, no errors, and writes share commits.

use clicker::bench_serve::{serve, ServeBenchOptions};

/// One load run at a time: run side by side on two cores, each starves the others' niced
/// workers (the presses run once saw no Ĥ refit in its 3 s while the labelling runs went on).
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn many_trainers_labelling_at_once_lose_nothing_and_get_no_errors() {
    let _machine = ONE_AT_A_TIME.lock().await;
    let report = serve(ServeBenchOptions {
        trainers: 40,
        seconds: 3.0,
        env: "cartpole".into(),
        seed: 0,
        rate: None,
        feedback: clicker::config::FeedbackMode::Pairs,
        watch_quota_seconds: None,
    })
    .await
    .expect("the load run");
    assert!(
        report.labels >= 100,
        "too few labels to mean anything: {report:?}"
    );
    assert_eq!(report.errors, 0, "{report:?}");
    assert_eq!(report.lost, 0, "{report:?}");
    assert_eq!(report.worker_status, "running", "{report:?}");
    // Group commit: with 40 trainers at once, an fsync carries several labels or leases.
    assert!(
        report.writes_per_commit > 1.5,
        "labels should share commits: {report:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn paced_trainers_offer_the_rate_asked_and_no_more() {
    let _machine = ONE_AT_A_TIME.lock().await;
    // 20 trainers at 100 labels/s together: one label every 200 ms each, far below what
    // the server can take, so the count is set by the pacing.
    let report = serve(ServeBenchOptions {
        trainers: 20,
        seconds: 3.0,
        env: "cartpole".into(),
        seed: 0,
        rate: Some(100.0),
        feedback: clicker::config::FeedbackMode::Pairs,
        watch_quota_seconds: None,
    })
    .await
    .expect("the paced run");
    assert_eq!(report.offered_labels_per_s, Some(100.0), "{report:?}");
    assert_eq!(report.errors, 0, "{report:?}");
    assert_eq!(report.lost, 0, "{report:?}");
    // 300 offered over 3 s (each trainer's first label at once, 15 per trainer at most).
    assert!(
        report.labels <= 320,
        "pacing should hold trainers to the rate: {report:?}"
    );
    assert!(
        report.labels >= 150,
        "paced trainers should get about the rate: {report:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn many_trainers_pressing_on_watch_clips_at_once_lose_nothing_and_get_no_errors() {
    let _machine = ONE_AT_A_TIME.lock().await;
    let report = serve(ServeBenchOptions {
        trainers: 40,
        seconds: 3.0,
        env: "cartpole".into(),
        seed: 0,
        rate: None,
        feedback: clicker::config::FeedbackMode::Evaluative,
        // Every request also counts the trainer's time watched; nobody meets it in 3 s.
        watch_quota_seconds: Some(86_400.0),
    })
    .await
    .expect("the load run");
    assert_eq!(report.feedback, "evaluative");
    assert!(
        report.presses >= 400,
        "too few presses to mean anything: {report:?}"
    );
    assert_eq!(report.errors, 0, "{report:?}");
    assert_eq!(report.lost, 0, "{report:?}");
    assert_eq!(report.labels, 0, "{report:?}");
    // The worker keeps crediting presses and refitting Ĥ while they flood in.
    assert!(report.h_refits >= 1, "{report:?}");
}
