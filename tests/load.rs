//! The load benchmark as a test: many trainers labelling at once through the real server while the worker trains; nothing lost, no errors, and labels share commits.

use clicker::bench_serve::{serve, ServeBenchOptions};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn many_trainers_labelling_at_once_lose_nothing_and_get_no_errors() {
    let report = serve(ServeBenchOptions {
        trainers: 40,
        seconds: 3.0,
        env: "cartpole".into(),
        seed: 0,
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
