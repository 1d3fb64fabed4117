//! The evaluative oracle over real HTTP: it watches a seeded clip, presses words of the vocabulary on frames of the clip, and stops at its press limit.

mod common;

use clicker::config::FeedbackMode;
use clicker::domain::ExperimentId;
use clicker::learn::evaluative::EvaluativeTeacher;
use clicker::learn::{Ppo, PpoConfig};
use clicker::oracle::{run_oracle, OracleOptions, OracleReport, OracleTeacher, PressReport};
use clicker::sim::ActionSpace;
use clicker::store::PressRow;
use common::{TestApp, ADMIN_TOKEN};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

/// An untrained CartPole policy: judging against it is as good as any for plumbing.
fn untrained_expert() -> Arc<Ppo> {
    Arc::new(
        Ppo::new(
            4,
            ActionSpace::Discrete(2),
            PpoConfig::for_env("cartpole"),
            0,
        )
        .expect("ppo"),
    )
}

fn options(app: &TestApp, experiment: i64, max_labels: usize) -> OracleOptions {
    OracleOptions {
        url: app.url.clone(),
        admin_token: ADMIN_TOKEN.into(),
        // Judges often and never stays silent, so a short clip gets several presses.
        teacher: OracleTeacher::Evaluative(EvaluativeTeacher {
            interval_s: 0.5,
            silence: 0.0,
            ..EvaluativeTeacher::default()
        }),
        experiment: Some(experiment),
        max_labels: Some(max_labels),
        idle_timeout: Some(Duration::from_millis(500)),
        delay: Duration::ZERO,
        seed: 3,
        expert: Some(untrained_expert()),
        spill: false,
        real_time: false,
    }
}

/// Runs the oracle to its end; what it pressed.
async fn presses_of(options: OracleOptions) -> PressReport {
    let report = run_oracle(options, Arc::new(AtomicBool::new(false)))
        .await
        .expect("the oracle runs");
    let OracleReport::Presses(report) = report else {
        panic!("an evaluative oracle reports presses: {report:?}");
    };
    report
}

/// Runs the oracle on `experiment` with no press limit and no idle timeout, to its end
/// (within 20 s): only the server can end the run.
async fn until_it_stops(app: &TestApp, experiment: ExperimentId) -> PressReport {
    let mut opts = options(app, experiment.0, 0);
    opts.max_labels = None;
    opts.idle_timeout = None;
    tokio::time::timeout(Duration::from_secs(20), presses_of(opts))
        .await
        .expect("the oracle stops by itself")
}

/// The presses stored in `experiment`: as many as the oracle reported.
async fn stored_presses(
    app: &TestApp,
    experiment: ExperimentId,
    report: &PressReport,
) -> Vec<PressRow> {
    let stored = app
        .store()
        .presses_after(experiment, 0, 100)
        .await
        .expect("presses");
    assert_eq!(stored.len(), report.presses, "stored against {report:?}");
    stored
}

#[tokio::test]
async fn the_evaluative_oracle_presses_vocabulary_words_on_frames_of_the_clip() {
    let app = TestApp::spawn().await;
    let experiment = app.experiment_with("watch", FeedbackMode::Evaluative).await;
    // 3 segments of 20 frames at 10 fps: 6 s of clip.
    let (clip, frames) = app.seed_watch_clip(experiment, 3, 10.0).await;
    let report = presses_of(options(&app, experiment.0, 3)).await;
    assert_eq!(report.clips, 1, "{report:?}");
    assert_eq!(report.presses, 3, "{report:?}");
    assert_eq!(report.good + report.bad, report.presses, "{report:?}");

    let stored = stored_presses(&app, experiment, &report).await;
    for p in &stored {
        assert_eq!(p.clip_id, clip);
        assert!(
            (0..frames).contains(&p.frame),
            "frame {} of {frames}",
            p.frame
        );
        assert!(
            (p.word == "good" && p.value == 1.0) || (p.word == "bad" && p.value == -1.0),
            "{} = {}",
            p.word,
            p.value
        );
        assert_eq!(p.display_fps, 10.0);
    }
    let goods = stored.iter().filter(|p| p.word == "good").count();
    assert_eq!(goods, report.good);
}

#[tokio::test]
async fn the_evaluative_oracle_uses_the_strongest_words_and_stops_when_idle() {
    let app = TestApp::spawn().await;
    let experiment = app
        .experiment_configured(
            "graded",
            clicker::config::ExperimentConfig {
                feedback: FeedbackMode::Both,
                evaluative: clicker::config::EvaluativeConfig {
                    vocabulary: clicker::config::FeedbackWord::graded(),
                    ..Default::default()
                },
                ..Default::default()
            },
        )
        .await;
    let (first, _) = app.seed_watch_clip(experiment, 2, 10.0).await;
    let (second, _) = app.seed_watch_clip(experiment, 2, 10.0).await;
    // No limit: it watches both clips, then finds none for the idle timeout and stops.
    let mut opts = options(&app, experiment.0, 0);
    opts.max_labels = None;
    let report = presses_of(opts).await;
    assert_eq!(report.clips, 2, "{report:?}");
    assert!(report.presses > 0, "{report:?}");
    let stored = stored_presses(&app, experiment, &report).await;
    assert!(stored.iter().any(|p| p.clip_id == first));
    assert!(stored.iter().any(|p| p.clip_id == second));
    // Goal (+100) is the strongest positive word, Terrible (−10) the strongest negative one.
    for p in &stored {
        assert!(
            (p.word == "goal" && p.value == 100.0) || (p.word == "terrible" && p.value == -10.0),
            "{} = {}",
            p.word,
            p.value
        );
    }
}

#[tokio::test]
async fn an_unknown_teacher_name_is_refused_with_the_list() {
    let error = OracleTeacher::parse("clicky").expect_err("unknown");
    assert!(error.contains("evaluative"), "{error}");
    assert!(error.contains("oracle"), "{error}");
    assert!(matches!(
        OracleTeacher::parse("mistake"),
        Ok(OracleTeacher::Pairs(_))
    ));
}

#[tokio::test]
async fn with_spill_late_presses_land_on_the_next_clip_naming_the_one_before() {
    let app = TestApp::spawn().await;
    let experiment = app.experiment_with("watch", FeedbackMode::Evaluative).await;
    // Two clips of 20 frames at 10 fps (2 s each), both ready: one follows the other.
    let (older, frames) = app.seed_watch_clip(experiment, 1, 10.0).await;
    let (newer, _) = app.seed_watch_clip(experiment, 1, 10.0).await;
    let mut late = options(&app, experiment.0, 1000);
    // Delays of 1-4 s on 2 s clips: many presses come after the clip's end.
    late.teacher = OracleTeacher::Evaluative(EvaluativeTeacher {
        interval_s: 0.5,
        silence: 0.0,
        min_delay_s: 1.0,
        ..EvaluativeTeacher::default()
    });
    late.spill = true;
    let report = presses_of(late).await;
    assert_eq!(report.clips, 2, "{report:?}");
    let stored = stored_presses(&app, experiment, &report).await;
    // The newest clip plays first: nothing came before it; the older one follows it.
    assert!(stored
        .iter()
        .filter(|p| p.clip_id == newer)
        .all(|p| p.after_clip.is_none()));
    let carried: Vec<_> = stored.iter().filter(|p| p.after_clip.is_some()).collect();
    assert!(!carried.is_empty(), "no press spilled: {stored:?}");
    assert!(carried
        .iter()
        .all(|p| p.clip_id == older && p.after_clip == Some(newer) && p.frame < frames));
}

#[tokio::test]
async fn in_real_time_the_oracle_plays_each_clip_out_and_sends_presses_as_they_come() {
    let app = TestApp::spawn().await;
    let experiment = app.experiment_with("watch", FeedbackMode::Evaluative).await;
    // One clip of 20 frames at 10 fps: 2 s of play.
    let (clip, frames) = app.seed_watch_clip(experiment, 1, 10.0).await;
    let mut paced = options(&app, experiment.0, 1000);
    paced.real_time = true;
    let began = std::time::Instant::now();
    let report = presses_of(paced).await;
    let took = began.elapsed();
    assert_eq!(report.clips, 1, "{report:?}");
    assert!(
        took >= Duration::from_secs_f64(frames as f64 / 10.0),
        "a 2 s clip watched in {took:?}"
    );
    let stored = stored_presses(&app, experiment, &report).await;
    assert!(stored.iter().all(|p| p.clip_id == clip));
    // Presses of the first second go out at its end, those of the second a second later.
    let (first, second): (Vec<_>, Vec<_>) = stored.iter().partition(|p| p.frame < 10);
    assert!(!first.is_empty() && !second.is_empty(), "{stored:?}");
    let first_sent = first.iter().map(|p| p.created_at).max().unwrap_or_default();
    let second_sent = second
        .iter()
        .map(|p| p.created_at)
        .min()
        .unwrap_or_default();
    assert!(
        second_sent - first_sent >= 300,
        "presses sent {first_sent} and {second_sent} ms: all at once, not as they came"
    );
    // Each press carries the wall-clock time of its frame: 100 ms a frame apart.
    for pair in stored.windows(2) {
        let (a, b) = (&pair[0], &pair[1]);
        let (at_a, at_b) = (a.client_at_ms.unwrap_or(0), b.client_at_ms.unwrap_or(0));
        assert_eq!(at_b - at_a, (b.frame - a.frame) * 100, "{a:?} {b:?}");
    }
}

#[tokio::test]
async fn the_evaluative_oracle_stops_once_the_experiment_has_all_its_presses() {
    let app = TestApp::spawn().await;
    // PPO learns on after the presses: the experiment keeps running past them.
    let mut config = clicker::config::ExperimentConfig {
        feedback: FeedbackMode::Evaluative,
        total_labels: Some(3),
        ..Default::default()
    };
    config.evaluative.combination = clicker::config::Combination::RewardShaping;
    let experiment = app.experiment_configured("three presses", config).await;
    // 6 s of clip at a press every 0.5 s: more presses than the experiment asks for.
    app.seed_watch_clip(experiment, 3, 10.0).await;
    // No limit and no idle timeout: only the experiment's 409 ends the run.
    let report = until_it_stops(&app, experiment).await;
    assert_eq!(report.clips, 1, "{report:?}");
    assert!(report.presses >= 3, "{report:?}");
    stored_presses(&app, experiment, &report).await;
}

#[tokio::test]
async fn the_evaluative_oracle_stops_once_its_trainer_has_watched_the_watch_quota() {
    let app = TestApp::spawn().await;
    let config = clicker::config::ExperimentConfig {
        feedback: FeedbackMode::Evaluative,
        watch_quota_seconds: Some(4.0),
        ..Default::default()
    };
    let experiment = app.experiment_configured("four seconds", config).await;
    // One clip of 6 s, more than the quota: the GET after it says the trainer is done.
    app.seed_watch_clip(experiment, 3, 10.0).await;
    // No limit and no idle timeout: only the quota's 204 ends the run.
    let report = until_it_stops(&app, experiment).await;
    assert_eq!(report.clips, 1, "{report:?}");
    stored_presses(&app, experiment, &report).await;
    let stats = app.store().trainer_stats(experiment).await.unwrap();
    assert!(stats[0].completed_at.is_some(), "{stats:?}");
}

#[tokio::test]
async fn the_evaluative_oracle_refuses_a_study_of_pairs_before_it_trains_an_expert() {
    let app = TestApp::spawn().await;
    let mut opts = options(&app, 1, 10);
    // No expert given: it would train one for minutes if it did not look first.
    opts.expert = None;
    let error = tokio::time::timeout(
        Duration::from_secs(5),
        run_oracle(opts, Arc::new(AtomicBool::new(false))),
    )
    .await
    .expect("refused at once")
    .expect_err("experiment 1 takes pairs");
    let said = format!("{error:#}");
    assert!(said.contains("asks for comparisons of pairs"), "{said}");
}

#[tokio::test]
async fn the_pair_oracle_refuses_a_study_of_presses_naming_the_teacher_it_needs() {
    let app = TestApp::spawn().await;
    let experiment = app.experiment_with("watch", FeedbackMode::Evaluative).await;
    let opts = OracleOptions {
        teacher: OracleTeacher::Pairs(clicker::learn::teacher::Teacher::Oracle),
        ..options(&app, experiment.0, 10)
    };
    let error = run_oracle(opts, Arc::new(AtomicBool::new(false)))
        .await
        .expect_err("a study of presses has no pairs");
    let said = format!("{error:#}");
    assert!(said.contains("--teacher evaluative"), "{said}");
}
