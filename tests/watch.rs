//! Evaluative feedback over real HTTP: the next clip to watch, good / bad presses (stored once, validated whole), the admin export, the /watch page and the dashboard's figures.

mod common;

use clicker::config::{ExperimentConfig, FeedbackMode, FeedbackWord};
use clicker::domain::{ExperimentId, TrainerId, WatchClipId};
use clicker::http::CreateExperiment;
use clicker::store::TrainerStatus;
use common::{TestApp, ADMIN_TOKEN};
use reqwest::header::{COOKIE, LOCATION, RETRY_AFTER, SET_COOKIE};
use reqwest::StatusCode;
use serde_json::{json, Value};

async fn me(app: &TestApp, token: &str) -> TrainerId {
    let body: Value = app
        .get("/api/v1/me", Some(token))
        .await
        .json()
        .await
        .expect("me");
    TrainerId(body["id"].as_i64().expect("id"))
}

fn press(id: &str, frame: i64, word: &str) -> Value {
    json!({"id": id, "frame": frame, "word": word, "at_ms": 1_700_000_000_000i64 + frame, "display_fps": 10.0})
}

async fn post_presses(
    app: &TestApp,
    token: &str,
    clip: WatchClipId,
    body: &Value,
) -> reqwest::Response {
    app.post_json(&format!("/api/v1/watch/{clip}/presses"), Some(token), body)
        .await
}

/// The status and the error body of a refused request, checking its shape.
async fn refused(response: reqwest::Response) -> (StatusCode, String) {
    let status = response.status();
    let body: Value = response.json().await.expect("a JSON error");
    assert!(body["error"]["code"].is_string(), "{body}");
    let message = body["error"]["message"].as_str().unwrap_or("").to_string();
    assert!(!message.is_empty(), "{body}");
    (status, message)
}

#[tokio::test]
async fn next_is_204_until_a_clip_exists_then_hands_out_its_segments_and_vocabulary() {
    let app = TestApp::spawn().await;
    let experiment = app.experiment_with("watch", FeedbackMode::Evaluative).await;
    let trainer = app.new_trainer("t").await;
    let next = format!("/api/v1/watch/next?experiment={experiment}");
    let response = app.get(&next, Some(&trainer)).await;
    assert_eq!(response.status(), StatusCode::NO_CONTENT);
    assert_eq!(response.headers()[RETRY_AFTER], "1");

    let (clip, frames) = app.seed_watch_clip(experiment, 3, 10.0).await;
    let response = app.get(&next, Some(&trainer)).await;
    assert_eq!(response.status(), StatusCode::OK);
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["clip_id"], clip.0);
    assert_eq!(body["experiment_id"], experiment.0);
    assert_eq!(body["fps"], 10.0);
    assert_eq!(body["frames"], frames);
    assert_eq!(
        (body["policy_version"].clone(), body["h_version"].clone()),
        (json!(1), json!(2))
    );
    let segments = body["segments"].as_array().expect("segments");
    assert_eq!(segments.len(), 3);
    let mut first = 0;
    for s in segments {
        assert_eq!(s["first_frame"], first, "{s}");
        first += s["frames"].as_i64().unwrap();
        for key in ["width", "height", "columns", "rows"] {
            assert!(s[key].as_i64().unwrap() > 0, "{key} in {s}");
        }
        let png = app.get(s["clip_url"].as_str().unwrap(), None).await;
        assert_eq!(png.status(), StatusCode::OK);
        assert_eq!(png.headers()["content-type"], "image/png");
    }
    assert_eq!(first, frames);
    assert_eq!(
        body["vocabulary"],
        json!([
            {"word": "good", "label": "Good", "key": "g", "value": 1.0},
            {"word": "bad", "label": "Bad", "key": "b", "value": -1.0},
        ])
    );
    let text = body.to_string();
    for hidden in [
        "true_return",
        "observations",
        "render_states",
        "true_rewards",
    ] {
        assert!(!text.contains(hidden), "{hidden} leaked: {text}");
    }

    // Excluding the clip the page plays leaves nothing; once watched, it is not handed again.
    let response = app
        .get(&format!("{next}&exclude={clip}"), Some(&trainer))
        .await;
    assert_eq!(response.status(), StatusCode::NO_CONTENT);
    let watched = post_presses(
        &app,
        &trainer,
        clip,
        &json!({"presses": [], "frames_watched": 5}),
    )
    .await;
    assert_eq!(watched.status(), StatusCode::OK);
    assert_eq!(
        app.get(&next, Some(&trainer)).await.status(),
        StatusCode::NO_CONTENT
    );
    let other = app.new_trainer("u").await;
    assert_eq!(app.get(&next, Some(&other)).await.status(), StatusCode::OK);
}

#[tokio::test]
async fn the_newest_clip_comes_first() {
    let app = TestApp::spawn().await;
    let experiment = app.experiment_with("watch", FeedbackMode::Both).await;
    let trainer = app.new_trainer("t").await;
    let (old, _) = app.seed_watch_clip(experiment, 1, 10.0).await;
    let (new, _) = app.seed_watch_clip(experiment, 1, 10.0).await;
    let next = format!("/api/v1/watch/next?experiment={experiment}");
    let body: Value = app.get_json(&next, Some(&trainer)).await;
    assert_eq!(body["clip_id"], new.0);
    let body: Value = app
        .get_json(&format!("{next}&exclude={new}"), Some(&trainer))
        .await;
    assert_eq!(body["clip_id"], old.0);
    assert_eq!(
        app.store().count_unwatched_clips(experiment).await.unwrap(),
        2
    );
}

#[tokio::test]
async fn after_a_clip_comes_the_one_made_right_after_it_unless_the_trainer_fell_far_behind() {
    let app = TestApp::spawn().await;
    // TAMER alone: the worker keeps one clip in stock, so a trainer may follow the clip
    // right after their last while at most two clips are newer than it.
    let experiment = app.experiment_with("watch", FeedbackMode::Evaluative).await;
    let mut clips = Vec::new();
    for _ in 0..3 {
        clips.push(app.seed_watch_clip(experiment, 1, 10.0).await.0);
    }
    let stock = || async { app.store().count_unwatched_clips(experiment).await.unwrap() };
    assert_eq!(stock().await, 3);
    let next = format!("/api/v1/watch/next?experiment={experiment}");
    let handed = |body: Value| body["clip_id"].as_i64().expect("a clip");
    let watch = |token: String, clip: WatchClipId| {
        let app = &app;
        async move {
            let body = json!({"presses": [], "frames_watched": 1});
            let response = post_presses(app, &token, clip, &body).await;
            assert_eq!(response.status(), StatusCode::OK);
        }
    };
    // Someone new starts at the newest clip, the latest policy; begun, it leaves the stock
    // (the worker would make the next one now).
    let newcomer = app.new_trainer("v").await;
    let body: Value = app.get_json(&next, Some(&newcomer)).await;
    assert_eq!(handed(body), clips[2].0);
    assert_eq!(stock().await, 3, "handing a clip out changes nothing");
    watch(newcomer.clone(), clips[2]).await;
    assert_eq!(stock().await, 0);
    let (trainer, late) = (app.new_trainer("t").await, app.new_trainer("u").await);
    // After the first clip comes the second, not the newest: the episode goes on.
    watch(trainer.clone(), clips[0]).await;
    watch(late.clone(), clips[0]).await;
    let body: Value = app.get_json(&next, Some(&trainer)).await;
    assert_eq!(handed(body), clips[1].0);
    // While the page plays the second (excluded, its view not yet recorded), the third.
    let playing = format!("{next}&exclude={}", clips[1]);
    let body: Value = app.get_json(&playing, Some(&trainer)).await;
    assert_eq!(handed(body), clips[2].0);
    // Three clips later, the one after the late trainer's last is too old: the newest.
    for _ in 0..3 {
        clips.push(app.seed_watch_clip(experiment, 1, 10.0).await.0);
    }
    let body: Value = app.get_json(&next, Some(&late)).await;
    assert_eq!(handed(body), clips[5].0);
    // Two newer than the one after the trainer's last still keep them in order.
    watch(trainer.clone(), clips[2]).await;
    watch(trainer.clone(), clips[1]).await;
    let body: Value = app.get_json(&next, Some(&trainer)).await;
    assert_eq!(handed(body), clips[3].0);
}

#[tokio::test]
async fn presses_are_stored_with_their_frame_and_the_servers_value_and_a_retry_adds_nothing() {
    let app = TestApp::spawn().await;
    let experiment = app
        .experiment_configured(
            "graded",
            ExperimentConfig {
                feedback: FeedbackMode::Evaluative,
                evaluative: clicker::config::EvaluativeConfig {
                    vocabulary: FeedbackWord::graded(),
                    ..Default::default()
                },
                ..Default::default()
            },
        )
        .await;
    let (clip, frames) = app.seed_watch_clip(experiment, 2, 10.0).await;
    let token = app.new_trainer("t").await;
    let trainer = me(&app, &token).await;
    let batch = json!({
        "presses": [press("a-1", 0, "good"), press("a-2", frames - 1, "terrible"), press("a_3", 7, "goal")],
        "frames_watched": frames,
    });
    let response = post_presses(&app, &token, clip, &batch).await;
    assert_eq!(response.status(), StatusCode::OK);
    let receipt: Value = response.json().await.unwrap();
    assert_eq!(receipt, json!({"accepted": 3, "duplicates": 0}));

    let rows = app.store().presses_after(experiment, 0, 10).await.unwrap();
    let stored: Vec<(i64, &str, f64)> = rows
        .iter()
        .map(|p| (p.frame, p.word.as_str(), p.value))
        .collect();
    assert_eq!(
        stored,
        vec![
            (0, "good", 5.0),
            (frames - 1, "terrible", -10.0),
            (7, "goal", 100.0)
        ]
    );
    assert!(rows
        .iter()
        .all(|p| p.clip_id == clip && p.trainer_id == trainer));
    assert_eq!(rows[2].client_at_ms, Some(1_700_000_000_007));
    assert_eq!(rows[0].display_fps, 10.0);
    assert_eq!(
        app.store().watch_views(experiment).await.unwrap(),
        vec![(clip, trainer, frames)]
    );

    // The answer to the first request was lost: the same batch again makes no new row.
    let again: Value = post_presses(&app, &token, clip, &batch)
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(again, json!({"accepted": 0, "duplicates": 3}));
    let mixed = json!({"presses": [press("a-1", 0, "good"), press("a-4", 3, "bad")]});
    let mixed: Value = post_presses(&app, &token, clip, &mixed)
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(mixed, json!({"accepted": 1, "duplicates": 1}));
    assert_eq!(app.store().count_presses(experiment).await.unwrap(), 4);
    // The experiment's API answer counts them: an evaluative experiment's progress.
    let shown: Value = app
        .get_json(
            &format!("/api/v1/experiments/{}", experiment.0),
            Some(&token),
        )
        .await;
    assert_eq!(
        (shown["presses"].clone(), shown["labels"].clone()),
        (json!(4), json!(0))
    );
    let session = app.admin_session().await;
    let overview = app.page_text("/admin", Some(&session.cookie)).await;
    assert!(
        overview.contains("<th class=\"num\">Presses</th>")
            && overview.contains("<td class=\"num\">4</td>"),
        "{overview}"
    );
    let scraped = app.get("/metrics", None).await.text().await.unwrap();
    let line = format!(
        "clicker_presses_total{{experiment=\"{}\",name=\"graded\"}} 4",
        experiment.0
    );
    assert!(scraped.contains(&line), "{scraped}");
}

#[tokio::test]
async fn a_press_names_the_clip_shown_before_its_own_and_only_one_of_the_same_experiment() {
    let app = TestApp::spawn().await;
    let experiment = app.experiment_with("watch", FeedbackMode::Evaluative).await;
    let other = app.experiment_with("other", FeedbackMode::Evaluative).await;
    let (before, _) = app.seed_watch_clip(experiment, 1, 10.0).await;
    let (clip, _) = app.seed_watch_clip(experiment, 1, 10.0).await;
    let (elsewhere, _) = app.seed_watch_clip(other, 1, 10.0).await;
    let token = app.new_trainer("t").await;
    let after = |id: &str, frame: i64, after_clip: Value| {
        let mut p = press(id, frame, "good");
        p["after_clip"] = after_clip;
        p
    };
    for (wrong, named) in [(elsewhere.0, elsewhere.0), (9999, 9999)] {
        let body = json!({"presses": [press("p-0", 2, "bad"), after("p-1", 1, json!(wrong))]});
        let (status, message) = refused(post_presses(&app, &token, clip, &body).await).await;
        assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
        assert!(
            message.contains(&format!("presses[1].after_clip {named}"))
                && message.contains(&format!("experiment {experiment}")),
            "{message}"
        );
    }
    assert_eq!(app.store().count_presses(experiment).await.unwrap(), 0);
    // The clip before, the clip itself (a replay), and none.
    let body = json!({"presses": [
        after("q-1", 1, json!(before.0)),
        after("q-2", 2, json!(clip.0)),
        press("q-3", 3, "bad"),
    ]});
    let response = post_presses(&app, &token, clip, &body).await;
    assert_eq!(response.status(), StatusCode::OK);
    let rows = app.store().presses_after(experiment, 0, 10).await.unwrap();
    let stored: Vec<Option<WatchClipId>> = rows.iter().map(|p| p.after_clip).collect();
    assert_eq!(stored, vec![Some(before), Some(clip), None]);
    let page: Value = app
        .get_json(
            &format!("/api/v1/experiments/{experiment}/presses"),
            Some(ADMIN_TOKEN),
        )
        .await;
    let shown: Vec<Value> = page["presses"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["after_clip"].clone())
        .collect();
    assert_eq!(shown, vec![json!(before.0), json!(clip.0), Value::Null]);
}

#[tokio::test]
async fn every_bad_batch_is_refused_with_a_message_and_writes_nothing() {
    let app = TestApp::spawn().await;
    let experiment = app.experiment_with("watch", FeedbackMode::Evaluative).await;
    let (clip, frames) = app.seed_watch_clip(experiment, 1, 10.0).await;
    let token = app.new_trainer("t").await;
    let many: Vec<Value> = (0..501)
        .map(|i| press(&format!("m{i}"), 0, "good"))
        .collect();
    let mut cases: Vec<(&str, Value, StatusCode, &str)> = vec![
        (
            "negative frame",
            json!({"presses": [press("x", -1, "good")]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "frame",
        ),
        (
            "frame past the end",
            json!({"presses": [press("x", frames, "good")]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "frame",
        ),
        (
            "unknown word",
            json!({"presses": [press("x", 0, "meh")]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "\"meh\"",
        ),
        (
            "display_fps zero",
            json!({"presses": [{"id": "x", "frame": 0, "word": "good", "display_fps": 0.0}]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "display_fps",
        ),
        (
            "display_fps too high",
            json!({"presses": [{"id": "x", "frame": 0, "word": "good", "display_fps": 241.0}]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "display_fps",
        ),
        (
            "no display_fps",
            json!({"presses": [{"id": "x", "frame": 0, "word": "good"}]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "display_fps",
        ),
        (
            "a client value",
            json!({"presses": [{"id": "x", "frame": 0, "word": "good", "display_fps": 10.0, "value": 99}]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "value",
        ),
        (
            "fractional frame",
            json!({"presses": [{"id": "x", "frame": 1.5, "word": "good", "display_fps": 10.0}]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "frame",
        ),
        (
            "empty id",
            json!({"presses": [press("", 0, "good")]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "id",
        ),
        (
            "odd id",
            json!({"presses": [press("a b", 0, "good")]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "id",
        ),
        (
            "long id",
            json!({"presses": [press(&"x".repeat(65), 0, "good")]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "id",
        ),
        (
            "id twice",
            json!({"presses": [press("x", 0, "good"), press("x", 1, "bad")]}),
            StatusCode::BAD_REQUEST,
            "twice",
        ),
        (
            "negative at_ms",
            json!({"presses": [{"id": "x", "frame": 0, "word": "good", "display_fps": 10.0, "at_ms": -5}]}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "at_ms",
        ),
        (
            "frames_watched past the end",
            json!({"presses": [], "frames_watched": frames + 1}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "frames_watched",
        ),
        (
            "negative frames_watched",
            json!({"presses": [], "frames_watched": -1}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "frames_watched",
        ),
        (
            "a download time past a minute",
            json!({"presses": [], "load_ms": 60_001}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "load_ms",
        ),
        (
            "no presses field",
            json!({"frames_watched": 1}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "presses",
        ),
        (
            "too many presses",
            json!({"presses": many}),
            StatusCode::BAD_REQUEST,
            "500",
        ),
    ];
    // A good press before a bad one must not be stored either.
    cases.push((
        "good then bad",
        json!({"presses": [press("ok", 0, "good"), press("bad", frames + 3, "good")]}),
        StatusCode::UNPROCESSABLE_ENTITY,
        "presses[1]",
    ));
    for (what, body, status, needle) in cases {
        let (got, message) = refused(post_presses(&app, &token, clip, &body).await).await;
        assert_eq!(got, status, "{what}: {message}");
        assert!(
            message.contains(needle),
            "{what}: {message:?} should mention {needle:?}"
        );
    }
    let (status, message) = refused(
        post_presses(
            &app,
            &token,
            clip,
            &json!({"presses": [press("x", 0, "meh")]}),
        )
        .await,
    )
    .await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(
        message.contains("\"good\"") && message.contains("\"bad\""),
        "lists the allowed words: {message}"
    );

    let (status, _) =
        refused(post_presses(&app, &token, WatchClipId(9999), &json!({"presses": []})).await).await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    let garbage = app
        .post_json(
            "/api/v1/watch/abc/presses",
            Some(&token),
            &json!({"presses": []}),
        )
        .await;
    assert_eq!(refused(garbage).await.0, StatusCode::NOT_FOUND);
    let raw = app
        .post_raw(
            &format!("/api/v1/watch/{clip}/presses"),
            &token,
            Some("application/json"),
            "{not json".into(),
        )
        .await;
    assert_eq!(refused(raw).await.0, StatusCode::BAD_REQUEST);
    let untyped = app
        .post_raw(
            &format!("/api/v1/watch/{clip}/presses"),
            &token,
            None,
            "{}".into(),
        )
        .await;
    assert_eq!(refused(untyped).await.0, StatusCode::UNSUPPORTED_MEDIA_TYPE);
    let anonymous = app
        .post_json(
            &format!("/api/v1/watch/{clip}/presses"),
            None,
            &json!({"presses": []}),
        )
        .await;
    assert_eq!(refused(anonymous).await.0, StatusCode::UNAUTHORIZED);

    assert_eq!(app.store().count_presses(experiment).await.unwrap(), 0);
    assert!(app
        .store()
        .watch_views(experiment)
        .await
        .unwrap()
        .is_empty());
}

#[tokio::test]
async fn an_experiment_of_pairs_refuses_clips_and_presses_with_a_clear_409() {
    let app = TestApp::spawn().await;
    let token = app.new_trainer("t").await;
    // Experiment 1 is the default one, which asks for pairs.
    let (status, message) = refused(
        app.get("/api/v1/watch/next?experiment=1", Some(&token))
            .await,
    )
    .await;
    assert_eq!(status, StatusCode::CONFLICT);
    assert!(
        message.contains("pairs") && message.contains("/api/v1/tasks/next"),
        "{message}"
    );
    // For good (feedback is fixed): code `closed`, which tells a client to stop asking.
    let body: Value = app
        .get("/api/v1/watch/next?experiment=1", Some(&token))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(body["error"]["code"], "closed", "{body}");
    let (clip, _) = app.seed_watch_clip(ExperimentId(1), 1, 10.0).await;
    let (status, message) = refused(
        post_presses(
            &app,
            &token,
            clip,
            &json!({"presses": [press("x", 0, "good")]}),
        )
        .await,
    )
    .await;
    assert_eq!(status, StatusCode::CONFLICT);
    assert!(message.contains("pairs"), "{message}");
    assert_eq!(app.store().count_presses(ExperimentId(1)).await.unwrap(), 0);
    // Asked for no experiment, a trainer who joined none is told none takes presses.
    let (status, message) = refused(app.get("/api/v1/watch/next", Some(&token)).await).await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    assert!(message.contains("?experiment="), "{message}");
    let (status, _) = refused(
        app.get("/api/v1/watch/next?experiment=77", Some(&token))
            .await,
    )
    .await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    let (status, _) = refused(
        app.get("/api/v1/watch/next?experiment=1&exclude=a", Some(&token))
            .await,
    )
    .await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
}

#[tokio::test]
async fn a_paused_experiment_hands_out_no_clips_and_a_paused_trainer_may_not_press() {
    let app = TestApp::spawn().await;
    let experiment = app.experiment_with("watch", FeedbackMode::Evaluative).await;
    let (clip, _) = app.seed_watch_clip(experiment, 1, 10.0).await;
    let token = app.new_trainer("t").await;
    let next = format!("/api/v1/watch/next?experiment={experiment}");
    // Without ?experiment= the newest running experiment that takes presses is found.
    assert_eq!(
        app.get("/api/v1/watch/next", Some(&token)).await.status(),
        StatusCode::OK
    );

    app.app.state.pause_experiment(experiment).await.unwrap();
    // As tasks/next answers a pause: nothing now, why, and when to ask again.
    let waiting = app.get(&next, Some(&token)).await;
    assert_eq!(waiting.status(), StatusCode::NO_CONTENT);
    assert_eq!(waiting.headers()["retry-after"], "5");
    let why = waiting.headers()["x-clicker-waiting"].to_str().unwrap();
    assert!(why.contains("is paused by its researcher"), "{why}");
    app.app.state.resume_experiment(experiment).await.unwrap();
    assert_eq!(app.get(&next, Some(&token)).await.status(), StatusCode::OK);

    let trainer = me(&app, &token).await;
    app.store()
        .set_trainer_status(&clicker::store::StatusChange {
            trainer,
            status: TrainerStatus::Paused,
            reason: Some("test"),
            by: clicker::store::ChangedBy::Admin,
            experiment: None,
        })
        .await
        .unwrap();
    let (status, _) = refused(app.get(&next, Some(&token)).await).await;
    assert_eq!(status, StatusCode::FORBIDDEN);
    let (status, message) = refused(
        post_presses(
            &app,
            &token,
            clip,
            &json!({"presses": [press("x", 0, "good")]}),
        )
        .await,
    )
    .await;
    assert_eq!(status, StatusCode::FORBIDDEN);
    assert!(message.contains("paused"), "{message}");
    assert_eq!(app.store().count_presses(experiment).await.unwrap(), 0);
}

#[tokio::test]
async fn the_admin_pages_the_press_export_and_a_trainer_may_not_read_it() {
    let app = TestApp::spawn().await;
    let experiment = app.experiment_with("watch", FeedbackMode::Evaluative).await;
    let (clip, _) = app.seed_watch_clip(experiment, 1, 10.0).await;
    let token = app.new_trainer("t").await;
    let trainer = me(&app, &token).await;
    let batch =
        json!({"presses": [press("p1", 1, "good"), press("p2", 2, "bad"), press("p3", 3, "good")]});
    assert_eq!(
        post_presses(&app, &token, clip, &batch).await.status(),
        StatusCode::OK
    );

    let path = format!("/api/v1/experiments/{experiment}/presses");
    let (status, _) = refused(app.get(&path, Some(&token)).await).await;
    assert_eq!(status, StatusCode::FORBIDDEN);
    assert_eq!(
        app.get(&path, None).await.status(),
        StatusCode::UNAUTHORIZED
    );

    let page: Value = app
        .get_json(&format!("{path}?limit=2"), Some(ADMIN_TOKEN))
        .await;
    let presses = page["presses"].as_array().unwrap();
    assert_eq!(presses.len(), 2);
    assert_eq!(presses[0]["trainer_id"], trainer.0);
    assert_eq!(presses[0]["clip_id"], clip.0);
    assert_eq!(
        (
            presses[1]["frame"].clone(),
            presses[1]["word"].clone(),
            presses[1]["value"].clone()
        ),
        (json!(2), json!("bad"), json!(-1.0))
    );
    assert_eq!(presses[1]["display_fps"], 10.0);
    assert_eq!(presses[1]["client_at_ms"], 1_700_000_000_002i64);
    assert!(presses[1]["created_at_ms"].as_i64().unwrap() > 0);
    let cursor = page["next_cursor"].as_i64().expect("a cursor");
    let rest: Value = app
        .get_json(&format!("{path}?limit=2&after={cursor}"), Some(ADMIN_TOKEN))
        .await;
    assert_eq!(rest["presses"].as_array().unwrap().len(), 1);
    assert_eq!(rest["presses"][0]["frame"], 3);
    assert!(rest["next_cursor"].is_null());
    // A full last page ends the walk too: no cursor to an empty page.
    let all: Value = app
        .get_json(&format!("{path}?limit=3"), Some(ADMIN_TOKEN))
        .await;
    assert_eq!(all["presses"].as_array().map(Vec::len), Some(3));
    assert!(all["next_cursor"].is_null(), "{all}");
    for bad in [
        "?limit=0",
        "?limit=1001",
        "?after=-1",
        "?after=x",
        "?nope=1",
    ] {
        let (status, _) = refused(app.get(&format!("{path}{bad}"), Some(ADMIN_TOKEN)).await).await;
        assert_eq!(status, StatusCode::BAD_REQUEST, "{bad}");
    }
    let (status, _) = refused(
        app.get("/api/v1/experiments/99/presses", Some(ADMIN_TOKEN))
            .await,
    )
    .await;
    assert_eq!(status, StatusCode::NOT_FOUND);
}

/// A browser without JavaScript: keeps the session cookie, does not follow redirects.
struct Browser {
    http: reqwest::Client,
    base: String,
    cookie: Option<String>,
}

impl Browser {
    fn new(app: &TestApp) -> Browser {
        Browser {
            http: common::no_redirects(),
            base: app.url.clone(),
            cookie: None,
        }
    }

    async fn get(&mut self, path: &str) -> reqwest::Response {
        let mut req = self.http.get(format!("{}{path}", self.base));
        if let Some(c) = &self.cookie {
            req = req.header(COOKIE, c);
        }
        let response = req.send().await.expect("request");
        if let Some(set) = response.headers().get(SET_COOKIE) {
            self.cookie = set
                .to_str()
                .ok()
                .and_then(|s| s.split(';').next())
                .map(str::to_string);
        }
        response
    }
}

fn location(response: &reqwest::Response) -> String {
    response
        .headers()
        .get(LOCATION)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string()
}

#[tokio::test]
async fn the_watch_page_shows_the_vocabulary_and_pages_send_trainers_where_their_study_wants_them()
{
    let app = TestApp::spawn().await;
    let watch = app.experiment_with("watch", FeedbackMode::Evaluative).await;
    let both = app.experiment_with("both", FeedbackMode::Both).await;
    let mut browser = Browser::new(&app);

    let page = browser.get(&format!("/watch?experiment={watch}")).await;
    assert_eq!(page.status(), StatusCode::OK);
    let csp = page.headers()["content-security-policy"]
        .to_str()
        .unwrap()
        .to_string();
    assert!(!csp.contains("unsafe-inline"), "{csp}");
    let html = page.text().await.unwrap();
    assert!(
        html.contains("data-word=\"good\"") && html.contains("data-key=\"g\""),
        "{html}"
    );
    assert!(html.contains("data-word=\"bad\"") && html.contains("data-key=\"b\""));
    assert!(html.contains("id=\"watch-canvas\"") && html.contains("data-frame=\"\""));
    assert!(html.contains("src=\"/static/watch.js\""));
    assert!(!html.contains("<script>"), "no inline script");
    assert!(!html.contains("to-label"), "no pairs to compare here");
    let js = browser.get("/static/watch.js").await;
    assert_eq!(js.status(), StatusCode::OK);
    assert!(js.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/javascript"));

    // /label of a study that takes only presses sends the trainer to /watch, and / too.
    let label = browser.get(&format!("/label?experiment={watch}")).await;
    assert_eq!(location(&label), format!("/watch?experiment={watch}"));
    assert_eq!(
        location(&browser.get("/").await),
        format!("/watch?experiment={watch}")
    );

    // A study of both: each page links to the other, and / offers both.
    let html = browser
        .get(&format!("/label?experiment={both}"))
        .await
        .text()
        .await
        .unwrap();
    assert!(
        html.contains(&format!("href=\"/watch?experiment={both}\"")),
        "{html}"
    );
    let html = browser
        .get(&format!("/watch?experiment={both}"))
        .await
        .text()
        .await
        .unwrap();
    assert!(
        html.contains(&format!("href=\"/label?experiment={both}\"")),
        "{html}"
    );
    let home = browser.get("/").await;
    assert_eq!(home.status(), StatusCode::OK);
    let html = home.text().await.unwrap();
    assert!(
        html.contains(&format!("/label?experiment={both}"))
            && html.contains(&format!("/watch?experiment={both}")),
        "{html}"
    );

    // A study of pairs: /watch says so and links to /label.
    let pairs = browser.get("/watch?experiment=1").await;
    assert_eq!(pairs.status(), StatusCode::CONFLICT);
    assert!(pairs.text().await.unwrap().contains("/label?experiment=1"));
    assert_eq!(
        browser.get("/watch?experiment=x").await.status(),
        StatusCode::BAD_REQUEST
    );
    assert_eq!(
        browser.get("/watch?experiment=99").await.status(),
        StatusCode::NOT_FOUND
    );
    // A query the pages cannot read is their "Bad link" page, not a plain-text 400.
    for path in ["/watch", "/label", "/", "/done", "/instructions"] {
        let twice = browser
            .get(&format!("{path}?experiment=1&experiment=2"))
            .await;
        assert_eq!(twice.status(), StatusCode::BAD_REQUEST, "{path}");
        assert!(
            twice.headers()["content-type"]
                .to_str()
                .unwrap()
                .starts_with("text/html"),
            "{path}"
        );
        let html = twice.text().await.unwrap();
        assert!(
            html.contains("Bad link") && html.contains("duplicate field"),
            "{path}: {html}"
        );
    }
}

#[tokio::test]
async fn a_cookie_session_may_press_from_our_pages_but_not_from_another_site() {
    let app = TestApp::spawn().await;
    let experiment = app.experiment_with("watch", FeedbackMode::Evaluative).await;
    let (clip, _) = app.seed_watch_clip(experiment, 1, 10.0).await;
    let mut browser = Browser::new(&app);
    browser
        .get(&format!("/watch?experiment={experiment}"))
        .await;
    let cookie = browser.cookie.clone().expect("a session");
    let next: Value = app
        .http
        .get(format!("{}/api/v1/watch/next", app.url))
        .header(COOKIE, &cookie)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(
        next["clip_id"], clip.0,
        "the page's experiment is the trainer's"
    );
    let foreign = app
        .http
        .post(format!("{}/api/v1/watch/{clip}/presses", app.url))
        .header(COOKIE, &cookie)
        .header("origin", "http://evil.example")
        .json(&json!({"presses": [press("evil", 0, "good")]}))
        .send()
        .await
        .unwrap();
    assert_eq!(foreign.status(), StatusCode::FORBIDDEN);
    assert_eq!(app.store().count_presses(experiment).await.unwrap(), 0);
    let host = app.url.trim_start_matches("http://").to_string();
    let own = app
        .http
        .post(format!("{}/api/v1/watch/{clip}/presses", app.url))
        .header(COOKIE, &cookie)
        .header("origin", format!("http://{host}"))
        .json(&json!({"presses": [press("own", 0, "good")]}))
        .send()
        .await
        .unwrap();
    assert_eq!(own.status(), StatusCode::OK);
    assert_eq!(app.store().count_presses(experiment).await.unwrap(), 1);
}

#[tokio::test]
async fn a_tamer_experiments_clips_are_captioned_as_played_on_h_not_by_a_policy_version() {
    let app = TestApp::spawn().await;
    let tamer = app.experiment_with("tamer", FeedbackMode::Evaluative).await;
    let both = app.experiment_with("both", FeedbackMode::Both).await;
    let session = app.admin_session().await;
    for (experiment, shown, not_shown) in [
        (tamer, "acting on Ĥ (TAMER), segment", "policy v"),
        (both, "policy v1, segment", "acting on Ĥ"),
    ] {
        app.seed_watch_clip(experiment, 1, 10.0).await;
        let html = app
            .page_text(
                &format!("/admin/experiments/{experiment}"),
                Some(&session.cookie),
            )
            .await;
        assert!(
            html.contains(shown) && !html.contains(not_shown),
            "{experiment}: {html}"
        );
    }
}

#[tokio::test]
async fn the_dashboard_shows_presses_by_word_clips_and_the_contributions_of_each_feedback() {
    let app = TestApp::spawn().await;
    let experiment = app.experiment_with("watch", FeedbackMode::Both).await;
    let (clip, _) = app.seed_watch_clip(experiment, 1, 10.0).await;
    let token = app.new_trainer("t").await;
    let batch = json!({"presses": [press("p1", 1, "good"), press("p2", 2, "good"), press("p3", 3, "bad")],
                       "frames_watched": 20});
    assert_eq!(
        post_presses(&app, &token, clip, &batch).await.status(),
        StatusCode::OK
    );
    for (name, value) in [
        ("h_train_loss", 0.4),
        ("beta", 0.9),
        ("reward_part_preferences", 0.7),
        ("reward_part_evaluative", 0.2),
    ] {
        app.store()
            .record_metric(experiment, 100, name, value)
            .await
            .unwrap();
    }
    let session = app.admin_session().await;
    let page = app
        .get_page(
            &format!("/admin/experiments/{experiment}"),
            Some(&session.cookie),
        )
        .await;
    assert_eq!(page.status(), StatusCode::OK);
    let html = page.text().await.unwrap();
    assert!(html.contains("id=\"presses\""), "{html}");
    assert!(html.contains("<dt>Presses</dt><dd>3</dd>"), "{html}");
    assert!(
        html.contains("good: 2") && html.contains("bad: 1"),
        "{html}"
    );
    assert!(html.contains("<dt>Watch clips</dt><dd>1</dd>"), "{html}");
    assert!(html.contains("<dt>Ĥ model</dt><dd>v2</dd>"), "{html}");
    assert!(
        html.contains("contribution of preferences") && html.contains("contribution of presses"),
        "{html}"
    );
    assert!(html.contains("Ĥ training loss"), "{html}");
    // With both kinds Ĥ is weighed by β into PPO's reward, and the page says so.
    assert!(html.contains("β, the weight of Ĥ"), "{html}");
    assert!(
        html.contains("<dt>Presses teach by</dt><dd>reward_shaping</dd>"),
        "{html}"
    );
    // TAMER alone: the agent acts on Ĥ, and no β weighs it.
    let tamer = app.experiment_with("tamer", FeedbackMode::Evaluative).await;
    app.store()
        .record_metric(tamer, 100, "h_train_loss", 0.4)
        .await
        .unwrap();
    let tamer_html = app
        .page_text(
            &format!("/admin/experiments/{tamer}"),
            Some(&session.cookie),
        )
        .await;
    assert!(
        tamer_html.contains("Ĥ training loss")
            && !tamer_html.contains("β")
            && tamer_html.contains("<dt>Presses teach by</dt><dd>tamer</dd>"),
        "{tamer_html}"
    );
    // Q augmentation: presses enter PPO's advantages, and the captions say so.
    let mut config = clicker::config::ExperimentConfig {
        feedback: FeedbackMode::Both,
        ..Default::default()
    };
    config.evaluative.combination = clicker::config::Combination::QAugmentation;
    let augmented = app.experiment_configured("augmented", config).await;
    for (name, value) in [("beta", 0.9), ("reward_part_evaluative", 0.2)] {
        app.store()
            .record_metric(augmented, 100, name, value)
            .await
            .unwrap();
    }
    let augmented_html = app
        .page_text(
            &format!("/admin/experiments/{augmented}"),
            Some(&session.cookie),
        )
        .await;
    assert!(
        augmented_html.contains("presses through the advantages")
            && augmented_html.contains("β, the weight of Ĥ in PPO")
            && !augmented_html.contains("adds to the reward PPO trains on"),
        "{augmented_html}"
    );
    // Each trainer's presses and time watched (20 frames at 10 fps), in the page and the API.
    assert!(
        html.contains("<th class=\"num\">Presses</th><th class=\"num\">Watched</th>")
            && html.contains("<td class=\"num\">3</td><td class=\"num\">2 s</td>"),
        "{html}"
    );
    let trainers: Value = app
        .get_json(
            &format!("/api/v1/experiments/{experiment}/trainers"),
            Some(ADMIN_TOKEN),
        )
        .await;
    assert_eq!(trainers["trainers"][0]["presses"], 3, "{trainers}");
    assert_eq!(
        trainers["trainers"][0]["watched_seconds"], 2.0,
        "{trainers}"
    );

    let csv = app
        .get_page(
            &format!("/admin/experiments/{experiment}/presses.csv"),
            Some(&session.cookie),
        )
        .await;
    assert_eq!(csv.status(), StatusCode::OK);
    assert!(csv.headers()["content-disposition"]
        .to_str()
        .unwrap()
        .contains("presses.csv"));
    let text = csv.text().await.unwrap();
    assert_eq!(text.lines().count(), 4, "{text}");
    assert!(text.lines().nth(3).unwrap().contains(",bad,-1,"), "{text}");
    let jsonl = app
        .get_page(
            &format!("/admin/experiments/{experiment}/presses.jsonl"),
            None,
        )
        .await;
    assert_ne!(jsonl.status(), StatusCode::OK, "the export needs the admin");
    // The clips the presses were given on, linked from the page.
    assert!(html.contains(&format!("/admin/experiments/{experiment}/watch-clips.csv")));
    for (path, cookie) in [
        ("watch-clips.csv", Some(&session.cookie)),
        ("watch-clips.jsonl", None),
    ] {
        let response = app
            .get_page(
                &format!("/admin/experiments/{experiment}/{path}"),
                cookie.map(|c| c.as_str()),
            )
            .await;
        if cookie.is_none() {
            assert_ne!(
                response.status(),
                StatusCode::OK,
                "the export needs the admin"
            );
            continue;
        }
        assert_eq!(response.status(), StatusCode::OK);
        let text = response.text().await.unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert!(
            lines[0].starts_with("id,experiment_id,env,policy_version,h_version,fps"),
            "{text}"
        );
        assert_eq!(lines.len(), 2, "the clip pressed on: {text}");
        assert!(
            lines[1].starts_with(&format!("{},{experiment},", clip.0)),
            "{text}"
        );
    }

    // An experiment of pairs shows none of it.
    let html = app
        .page_text("/admin/experiments/1", Some(&session.cookie))
        .await;
    assert!(!html.contains("id=\"presses\""));
    assert!(!html.contains("<th class=\"num\">Watched</th>"));
}

#[tokio::test]
async fn instructions_come_first_and_then_lead_to_the_page_the_study_wants() {
    let app = TestApp::spawn().await;
    let mut ids = Vec::new();
    for (name, feedback) in [
        ("only presses", FeedbackMode::Evaluative),
        ("both kinds", FeedbackMode::Both),
    ] {
        let row = app
            .app
            .state
            .create_experiment(&CreateExperiment {
                name: name.into(),
                env: "cartpole".into(),
                config: ExperimentConfig {
                    feedback,
                    instructions: "Press **good** when the pole stays up.".into(),
                    ..Default::default()
                },
            })
            .await
            .unwrap();
        ids.push(row.id);
    }
    let mut browser = Browser::new(&app);
    for (id, to, expected) in [
        (ids[0], None, format!("/watch?experiment={}", ids[0])),
        (ids[1], None, format!("/label?experiment={}", ids[1])),
        (
            ids[1],
            Some("watch"),
            format!("/watch?experiment={}", ids[1]),
        ),
    ] {
        let watch = browser.get(&format!("/watch?experiment={id}")).await;
        if to.is_none() {
            // Until they are read (the second form on the same page reads them again).
            assert_eq!(location(&watch), format!("/instructions?experiment={id}"));
        }
        let html = browser
            .get(&format!("/instructions?experiment={id}"))
            .await
            .text()
            .await
            .unwrap();
        assert!(html.contains("<strong>good</strong>"), "{html}");
        assert_eq!(html.contains("id=\"start-watch\""), id == ids[1], "{html}");
        let csrf = common::csrf_of(&html).expect("csrf");
        let experiment = id.to_string();
        let mut fields = vec![("experiment", experiment.as_str()), ("csrf", csrf.as_str())];
        if let Some(to) = to {
            fields.push(("to", to));
        }
        let read = app
            .post_form("/instructions", browser.cookie.as_deref(), &fields)
            .await;
        assert_eq!(location(&read), expected);
        if to.is_none() && id == ids[1] {
            continue;
        }
        assert_eq!(browser.get(&expected).await.status(), StatusCode::OK);
    }
}

#[tokio::test]
async fn while_presses_come_first_trainers_are_sent_to_watch_then_may_compare_pairs() {
    let app = TestApp::spawn().await;
    let id = app
        .experiment_configured(
            "presses first",
            ExperimentConfig {
                feedback: FeedbackMode::Both,
                evaluative: clicker::config::EvaluativeConfig {
                    presses_first: Some(2),
                    ..Default::default()
                },
                ..Default::default()
            },
        )
        .await;
    let mut browser = Browser::new(&app);
    let watch = format!("/watch?experiment={id}");
    assert_eq!(
        location(&browser.get(&format!("/label?experiment={id}")).await),
        watch
    );
    assert_eq!(
        location(&browser.get(&format!("/?experiment={id}")).await),
        watch
    );
    let html = browser.get(&watch).await.text().await.unwrap();
    assert!(
        !html.contains("to-label"),
        "no pairs to compare yet: {html}"
    );

    let (clip, _) = app.seed_watch_clip(id, 1, 10.0).await;
    let token = app.new_trainer("t").await;
    // A client asking for pairs meanwhile is told why none come, and to ask again later.
    let next = app
        .get(&format!("/api/v1/tasks/next?experiment={id}"), Some(&token))
        .await;
    assert_eq!(next.status(), StatusCode::NO_CONTENT);
    let waiting = next
        .headers()
        .get("x-clicker-waiting")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    assert!(
        waiting.contains("takes 2 good / bad presses on /watch before its first pairs"),
        "{waiting:?}"
    );
    let batch = json!({"presses": [press("p1", 1, "good"), press("p2", 2, "bad")]});
    assert_eq!(
        post_presses(&app, &token, clip, &batch).await.status(),
        StatusCode::OK
    );
    // With the presses in, both kinds are open as in any study of both.
    let label = browser.get(&format!("/label?experiment={id}")).await;
    assert_eq!(label.status(), StatusCode::OK);
    let html = browser.get(&watch).await.text().await.unwrap();
    assert!(html.contains("to-label"), "{html}");
}

#[tokio::test]
async fn with_all_the_presses_it_asks_for_an_experiment_hands_out_no_more_clips() {
    let app = TestApp::spawn().await;
    // PPO learns on after the presses (reward shaping): the experiment keeps running.
    let mut config = ExperimentConfig {
        feedback: FeedbackMode::Evaluative,
        total_labels: Some(2),
        ..ExperimentConfig::default()
    };
    config.evaluative.combination = clicker::config::Combination::RewardShaping;
    let experiment = app.experiment_configured("two presses", config).await;
    let (clip, _) = app.seed_watch_clip(experiment, 1, 10.0).await;
    let token = app.new_trainer("t").await;
    let next = format!("/api/v1/watch/next?experiment={experiment}");
    assert_eq!(app.get(&next, Some(&token)).await.status(), StatusCode::OK);
    let body = json!({"presses": [press("a", 1, "good"), press("b", 2, "bad")]});
    assert_eq!(
        post_presses(&app, &token, clip, &body).await.status(),
        StatusCode::OK
    );
    let closed = app.get(&next, Some(&token)).await;
    assert_eq!(closed.status(), StatusCode::CONFLICT);
    let body: Value = closed.json().await.unwrap();
    // `closed`, not `conflict`: nothing more will come, so a client stops asking.
    assert_eq!(body["error"]["code"], "closed", "{body}");
    let message = body["error"]["message"].as_str().unwrap_or("");
    assert!(message.contains("has all the 2 presses"), "{message}");
    // Presses still in flight on the clip on screen are kept, never refused.
    let late = json!({"presses": [press("c", 3, "good")]});
    assert_eq!(
        post_presses(&app, &token, clip, &late).await.status(),
        StatusCode::OK
    );
    assert_eq!(app.store().count_presses(experiment).await.unwrap(), 3);

    app.store()
        .set_experiment_status(experiment, clicker::store::ExperimentStatus::Finished, None)
        .await
        .unwrap();
    let (status, message) = refused(app.get(&next, Some(&token)).await).await;
    assert_eq!(status, StatusCode::CONFLICT);
    assert!(message.contains("is finished"), "{message}");
}

#[tokio::test]
async fn a_trainer_who_has_watched_the_watch_quota_gets_the_completion_code_and_no_more_clips() {
    let app = TestApp::spawn().await;
    let config = ExperimentConfig {
        feedback: FeedbackMode::Evaluative,
        watch_quota_seconds: Some(3.0),
        completion_code: Some("W4TCHED".into()),
        ..ExperimentConfig::default()
    };
    let experiment = app.experiment_configured("watch quota", config).await;
    // 20 frames at 10 fps: 2 s each.
    let (first, frames) = app.seed_watch_clip(experiment, 1, 10.0).await;
    assert_eq!(frames, 20);
    let token = app.new_trainer("t").await;
    let done = format!("/done?experiment={experiment}");
    let next = format!("/api/v1/watch/next?experiment={experiment}");
    let report = |clip: WatchClipId, frames_watched: i64, presses: Value| {
        let app = &app;
        let token = token.clone();
        async move {
            let response = post_presses(
                app,
                &token,
                clip,
                &json!({"presses": presses, "frames_watched": frames_watched}),
            )
            .await;
            assert_eq!(response.status(), StatusCode::OK);
            response.json::<Value>().await.unwrap()
        }
    };

    let body: Value = app.get_json(&next, Some(&token)).await;
    assert_eq!(body["clip_id"].as_i64(), Some(first.0));
    let receipt = report(first, 10, json!([press("a", 3, "good")])).await;
    assert_eq!(receipt["progress"]["watched_seconds"], 1.0, "{receipt}");
    assert_eq!(receipt["progress"]["completed"], false);
    assert!(receipt.get("done_url").is_none(), "{receipt}");
    // The whole clip, then a replay of it: each clip counts once, to its furthest frame.
    report(first, 20, json!([])).await;
    let receipt = report(first, 20, json!([press("b", 5, "bad")])).await;
    assert_eq!(receipt["progress"]["watched_seconds"], 2.0, "{receipt}");
    let page = app.get(&done, Some(&token)).await.text().await.unwrap();
    assert!(!page.contains("W4TCHED"), "not before the quota: {page}");
    assert!(page.contains("Watch 1 s more"), "{page}");

    let (second, _) = app.seed_watch_clip(experiment, 1, 10.0).await;
    let body: Value = app.get_json(&next, Some(&token)).await;
    assert_eq!(body["clip_id"].as_i64(), Some(second.0));
    let receipt = report(second, 10, json!([])).await;
    assert_eq!(receipt["progress"]["watched_seconds"], 3.0, "{receipt}");
    assert_eq!(receipt["progress"]["completed"], true);
    assert_eq!(receipt["done_url"], done.as_str());

    // No more clips; the page to go to comes with the 204, as tasks/next says it for pairs.
    app.seed_watch_clip(experiment, 1, 10.0).await;
    let refused = app.get(&next, Some(&token)).await;
    assert_eq!(refused.status(), StatusCode::NO_CONTENT);
    assert_eq!(refused.headers()["x-clicker-done"], done.as_str());
    // Presses still in flight on the clip on screen are kept.
    let late = report(second, 12, json!([press("c", 11, "good")])).await;
    assert_eq!(late["accepted"], 1);
    let page = app.get(&done, Some(&token)).await.text().await.unwrap();
    assert!(page.contains("W4TCHED"), "{page}");
    assert!(page.contains("3 s of the 3 s asked for"), "{page}");
    let stats = app.store().trainer_stats(experiment).await.unwrap();
    assert!(stats[0].completed_at.is_some(), "{stats:?}");

    // Someone who has not watched yet still gets clips.
    let other = app.new_trainer("u").await;
    assert_eq!(app.get(&next, Some(&other)).await.status(), StatusCode::OK);
}

#[tokio::test]
async fn claiming_whole_clips_at_once_is_credited_what_real_time_allows_not_the_quota() {
    let app = TestApp::spawn().await;
    let config = ExperimentConfig {
        feedback: FeedbackMode::Evaluative,
        watch_quota_seconds: Some(60.0),
        completion_code: Some("N0TYET".into()),
        ..ExperimentConfig::default()
    };
    let experiment = app.experiment_configured("a minute", config).await;
    // Three clips of 20 frames at 1 fps: 60 s in all, the quota.
    let mut clips = Vec::new();
    for _ in 0..3 {
        clips.push(app.seed_watch_clip(experiment, 1, 1.0).await.0);
    }
    let token = app.new_trainer("in a hurry").await;
    let mut receipt = Value::Null;
    for clip in clips {
        let response = post_presses(
            &app,
            &token,
            clip,
            &json!({"presses": [], "frames_watched": 20}),
        )
        .await;
        assert_eq!(response.status(), StatusCode::OK);
        receipt = response.json().await.unwrap();
    }
    let watched = receipt["progress"]["watched_seconds"].as_f64().unwrap();
    assert!(
        (5.0..10.0).contains(&watched),
        "the first report's allowance and the seconds that passed, not 60: {receipt}"
    );
    assert_eq!(receipt["progress"]["completed"], false, "{receipt}");
    // The trainers table counts the same seconds as the quota.
    let trainers = app
        .get_json(
            &format!("/api/v1/experiments/{experiment}/trainers"),
            Some(ADMIN_TOKEN),
        )
        .await;
    let listed = trainers["trainers"][0]["watched_seconds"].as_f64().unwrap();
    assert!((5.0..10.0).contains(&listed), "{trainers}");
    let page = app
        .page_text(&format!("/done?experiment={experiment}"), None)
        .await;
    assert!(!page.contains("N0TYET"), "{page}");
    let done = app
        .get(&format!("/done?experiment={experiment}"), Some(&token))
        .await
        .text()
        .await
        .unwrap();
    assert!(!done.contains("N0TYET"), "{done}");
}

#[tokio::test]
async fn in_a_study_of_both_a_trainer_completes_once_each_quota_is_met() {
    let app = TestApp::spawn().await;
    let config = ExperimentConfig {
        feedback: FeedbackMode::Both,
        quota: Some(1),
        watch_quota_seconds: Some(2.0),
        completion_code: Some("B0TH".into()),
        ..ExperimentConfig::default()
    };
    let experiment = app.experiment_configured("both quotas", config).await;
    let (clip, _) = app.seed_watch_clip(experiment, 1, 10.0).await;
    let token = app.new_trainer("t").await;
    let done = format!("/done?experiment={experiment}");
    let receipt: Value = post_presses(
        &app,
        &token,
        clip,
        &json!({"presses": [], "frames_watched": 20}),
    )
    .await
    .json()
    .await
    .unwrap();
    assert_eq!(receipt["progress"]["watched_seconds"], 2.0, "{receipt}");
    assert_eq!(
        receipt["progress"]["completed"], false,
        "a pair is still owed"
    );
    assert!(receipt.get("done_url").is_none(), "{receipt}");
    let next = app
        .get(
            &format!("/api/v1/watch/next?experiment={experiment}"),
            Some(&token),
        )
        .await;
    assert_eq!(next.headers()["x-clicker-done"], done.as_str());
    let page = app.get(&done, Some(&token)).await.text().await.unwrap();
    assert!(
        page.contains("Not finished yet") && page.contains("Compare 1 more pair"),
        "{page}"
    );
    assert!(
        page.contains(&format!("href=\"/label?experiment={experiment}\"")),
        "{page}"
    );
    assert!(!page.contains("B0TH"), "{page}");

    app.seed_rendered_pair_in(experiment, 0.1).await;
    let task: Value = app
        .get_json(
            &format!("/api/v1/tasks/next?experiment={experiment}"),
            Some(&token),
        )
        .await;
    let labelled: Value = app
        .post_json(
            &format!("/api/v1/tasks/{}/label", task["id"]),
            Some(&token),
            &json!({"choice": "left"}),
        )
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(labelled["progress"]["completed"], true, "{labelled}");
    assert_eq!(labelled["done_url"], done.as_str());
    let page = app.get(&done, Some(&token)).await.text().await.unwrap();
    assert!(page.contains("B0TH"), "{page}");
}
