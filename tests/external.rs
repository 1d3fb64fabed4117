//! Clients that bring their own environment, over real HTTP: segment uploads (GIF, PNG filmstrips, WebM/MP4), validation and bounds, pairs queued uniformly or by the client's priority, labels pulled back; clips uploaded for /watch and the presses on them pulled back.

mod common;

use common::{gif, TestApp, ADMIN_TOKEN};
use image::{Rgba, RgbaImage};
use reqwest::StatusCode;
use serde_json::{json, Value};

/// A PNG filmstrip of `columns` × `rows` tiles of `w` × `h`.
fn filmstrip(columns: u32, rows: u32, w: u32, h: u32) -> Vec<u8> {
    let strip = RgbaImage::from_pixel(columns * w, rows * h, Rgba([10, 200, 10, 255]));
    let mut png = Vec::new();
    strip
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .expect("png encodes");
    png
}

async fn upload(
    app: &TestApp,
    experiment: i64,
    token: &str,
    clip: &[u8],
    meta: Option<&Value>,
) -> reqwest::Response {
    app.upload_clip(experiment, "segments", token, clip, meta)
        .await
}

/// Workers on (the tests that call this start the app with them), so the check can fail:
/// the default experiment's worker runs, the external experiment's must not.
fn assert_no_simulation_runs(app: &TestApp, experiment: i64) {
    assert!(
        app.app
            .state
            .workers
            .is_running(clicker::domain::ExperimentId(1)),
        "the default experiment's worker runs (workers are on)"
    );
    assert!(
        !app.app
            .state
            .workers
            .is_running(clicker::domain::ExperimentId(experiment)),
        "no simulation runs for an external experiment"
    );
}

async fn external_experiment(app: &TestApp, name: &str, config: Value) -> i64 {
    app.external_experiment(name, config).await
}

#[tokio::test]
async fn uploaded_gifs_are_paired_uniformly_labelled_by_trainers_and_pulled_back() {
    let app = TestApp::spawn_with(|c| c.start_workers = true).await;
    let id = external_experiment(&app, "my-robot", json!({"redundancy": 1})).await;

    let first = upload(
        &app,
        id,
        ADMIN_TOKEN,
        &gif(12, 64),
        Some(&json!({"client_ref": "ep1-a"})),
    )
    .await;
    assert_eq!(first.status(), StatusCode::CREATED);
    let first: Value = first.json().await.unwrap();
    assert_eq!(first["frames"], 12);
    assert_eq!(first["fps"], 25.0, "the GIF's own 40 ms delay");
    assert_eq!(
        first["task_ids"].as_array().unwrap().len(),
        0,
        "nothing to pair with yet"
    );

    let second = upload(
        &app,
        id,
        ADMIN_TOKEN,
        &gif(10, 64),
        Some(&json!({"client_ref": "ep1-b", "observations": vec![vec![0.5f32; 3]; 10]})),
    )
    .await;
    assert_eq!(second.status(), StatusCode::CREATED);
    let second: Value = second.json().await.unwrap();
    let task_id = second["task_ids"][0].as_i64().expect("a pair was queued");

    // A trainer gets the pair like any other, with both filmstrips served.
    let trainer = app.new_trainer("crowd").await;
    let task: Value = app
        .get_json(
            &format!("/api/v1/tasks/next?experiment={id}"),
            Some(&trainer),
        )
        .await;
    assert_eq!(task["id"].as_i64(), Some(task_id));
    for clip in task["clips"].as_array().unwrap() {
        let png = app.get(clip["url"].as_str().unwrap(), None).await;
        assert_eq!(png.status(), StatusCode::OK);
        let image = image::load_from_memory(&png.bytes().await.unwrap()).unwrap();
        assert_eq!(
            image.width(),
            clip["columns"].as_u64().unwrap() as u32 * 64,
            "the filmstrip is tiled as its layout says"
        );
        let gif = app.get(clip["gif_url"].as_str().unwrap(), None).await;
        assert_eq!(
            gif.status(),
            StatusCode::OK,
            "the original GIF is kept for download"
        );
    }
    let labelled = app
        .post_json(
            &format!("/api/v1/tasks/{task_id}/label"),
            Some(&trainer),
            &json!({"choice": "right"}),
        )
        .await;
    assert_eq!(labelled.status(), StatusCode::CREATED);

    // The client pulls the label back, with the segment ids its uploads were answered with.
    let labels: Value = app
        .get_json(
            &format!("/api/v1/experiments/{id}/labels"),
            Some(ADMIN_TOKEN),
        )
        .await;
    let label = &labels["labels"][0];
    assert_eq!(label["choice"], "right");
    let ids = [
        label["left_segment_id"].as_i64().unwrap(),
        label["right_segment_id"].as_i64().unwrap(),
    ];
    let uploaded = [
        first["segment_id"].as_i64().unwrap(),
        second["segment_id"].as_i64().unwrap(),
    ];
    assert!(
        ids.contains(&uploaded[0]) && ids.contains(&uploaded[1]),
        "{label}"
    );
    // …and the names it gave them, so it need not have kept the ids.
    let name_of = |side: &str| {
        let id = label[format!("{side}_segment_id")].as_i64().unwrap();
        let wanted = if id == uploaded[0] { "ep1-a" } else { "ep1-b" };
        (label[format!("{side}_client_ref")].clone(), wanted)
    };
    for side in ["left", "right"] {
        let (got, wanted) = name_of(side);
        assert_eq!(got, wanted, "{label}");
    }
    assert_no_simulation_runs(&app, id);
}

#[tokio::test]
async fn a_client_queues_its_own_pairs_by_priority() {
    let app = TestApp::spawn().await;
    let id = external_experiment(&app, "ranked", json!({"pairing": "client"})).await;
    let mut segments = Vec::new();
    for i in 0..3 {
        let meta = json!({"frames": 4, "columns": 2, "fps": 10.0, "client_ref": format!("s{i}")});
        let response = upload(&app, id, ADMIN_TOKEN, &filmstrip(2, 2, 32, 24), Some(&meta)).await;
        assert_eq!(response.status(), StatusCode::CREATED);
        let body: Value = response.json().await.unwrap();
        assert_eq!(
            body["task_ids"].as_array().unwrap().len(),
            0,
            "client pairing queues nothing itself"
        );
        assert_eq!(
            (body["width"].as_u64(), body["height"].as_u64()),
            (Some(32), Some(24))
        );
        segments.push(body["segment_id"].as_i64().unwrap());
    }
    let pair = |left: i64, right: i64, priority: f64| json!({"left_segment_id": left, "right_segment_id": right, "priority": priority});
    let low: Value = app
        .post_json(
            &format!("/api/v1/experiments/{id}/pairs"),
            Some(ADMIN_TOKEN),
            &pair(segments[0], segments[1], 1.0),
        )
        .await
        .json()
        .await
        .unwrap();
    let high = app
        .post_json(
            &format!("/api/v1/experiments/{id}/pairs"),
            Some(ADMIN_TOKEN),
            &pair(segments[1], segments[2], 5.0),
        )
        .await;
    assert_eq!(high.status(), StatusCode::CREATED);
    let high: Value = high.json().await.unwrap();
    let trainer = app.new_trainer("t").await;
    let task: Value = app
        .get_json(
            &format!("/api/v1/tasks/next?experiment={id}"),
            Some(&trainer),
        )
        .await;
    assert_eq!(
        task["id"], high["task_id"],
        "the higher priority goes first"
    );
    assert_ne!(task["id"], low["task_id"]);

    let same = app
        .post_json(
            &format!("/api/v1/experiments/{id}/pairs"),
            Some(ADMIN_TOKEN),
            &pair(segments[0], segments[0], 0.0),
        )
        .await;
    assert_eq!(same.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let foreign = app
        .post_json(
            &format!("/api/v1/experiments/{id}/pairs"),
            Some(ADMIN_TOKEN),
            &pair(segments[0], 99_999, 0.0),
        )
        .await;
    assert_eq!(foreign.status(), StatusCode::NOT_FOUND);
}

#[tokio::test]
async fn bad_uploads_get_clear_4xx_and_store_nothing() {
    let app = TestApp::spawn_with(|c| c.max_upload_bytes = 200_000).await;
    let id = external_experiment(&app, "strict", json!({})).await;
    let error = |response: reqwest::Response| async move {
        let status = response.status();
        let body: Value = response.json().await.unwrap_or(Value::Null);
        (
            status,
            body["error"]["message"].as_str().unwrap_or("").to_string(),
        )
    };

    let mp4 = include_bytes!("fixtures/bars.mp4");
    let (status, message) = error(upload(&app, id, ADMIN_TOKEN, mp4, None).await).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(
        message.contains("mp4") && message.contains("frames"),
        "{message}"
    );

    let (status, message) = error(upload(&app, id, ADMIN_TOKEN, b"not an image", None).await).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(message.contains("not a GIF, PNG, MP4 or WebM"), "{message}");

    let png = filmstrip(3, 1, 20, 20);
    let (status, message) =
        error(upload(&app, id, ADMIN_TOKEN, &png, Some(&json!({"fps": 10.0}))).await).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(message.contains("frames"), "{message}");

    let (status, message) = error(
        upload(
            &app,
            id,
            ADMIN_TOKEN,
            &gif(4, 16),
            Some(&json!({"observations": [[1.0]]})),
        )
        .await,
    )
    .await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(message.contains("one row per frame"), "{message}");

    for (meta, says) in [
        (
            json!({"observations": [[1.0, 2.0], [1.0], [1.0, 2.0], [1.0, 2.0]]}),
            "row 1 has 1",
        ),
        (json!({"actions": [[], [], [], []]}), "must not be empty"),
        (
            json!({"true_rewards": [1.0, 2.0]}),
            "one number per frame (4)",
        ),
        (json!({"client_ref": "x".repeat(129)}), "1-128"),
        (json!({"client_ref": "\u{202e}gnp.exe"}), "U+202E"),
    ] {
        let (status, message) =
            error(upload(&app, id, ADMIN_TOKEN, &gif(4, 16), Some(&meta)).await).await;
        assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{meta}");
        assert!(message.contains(says), "{meta}: {message}");
    }
    // A meta that is not JSON at all is malformed (400), as a JSON body's syntax is.
    let (content_type, body) = common::multipart(&gif(4, 16), Some(&json!({"MARK": 1})));
    let text = String::from_utf8_lossy(&body).replace(r#"{"MARK":1}"#, "{not json");
    let raw = app
        .http
        .post(format!("{}/api/v1/experiments/{id}/segments", app.url))
        .bearer_auth(ADMIN_TOKEN)
        .header("content-type", content_type)
        .body(text.into_bytes())
        .send()
        .await
        .unwrap();
    let (status, message) = error(raw).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert!(message.contains("meta is not valid JSON"), "{message}");

    let (status, message) = error(
        upload(
            &app,
            id,
            ADMIN_TOKEN,
            &gif(4, 16),
            Some(&json!({"colour": "red"})),
        )
        .await,
    )
    .await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(message.contains("colour"), "{message}");

    let huge = vec![b'G'; 300_000];
    let (status, _) = error(upload(&app, id, ADMIN_TOKEN, &huge, None).await).await;
    assert_eq!(status, StatusCode::PAYLOAD_TOO_LARGE);

    let no_clip = app
        .http
        .post(format!("{}/api/v1/experiments/{id}/segments", app.url))
        .bearer_auth(ADMIN_TOKEN)
        .header("content-type", "application/json")
        .body("{}")
        .send()
        .await
        .unwrap();
    assert_eq!(no_clip.status(), StatusCode::UNSUPPORTED_MEDIA_TYPE);

    let trainer = app.new_trainer("t").await;
    let (status, _) = error(upload(&app, id, &trainer, &gif(4, 16), None).await).await;
    assert_eq!(status, StatusCode::FORBIDDEN, "trainers cannot upload");
    let (status, message) = error(upload(&app, 1, ADMIN_TOKEN, &gif(4, 16), None).await).await;
    assert_eq!(
        status,
        StatusCode::CONFLICT,
        "the default experiment simulates cartpole"
    );
    assert!(message.contains("external"), "{message}");

    let ok = upload(
        &app,
        id,
        ADMIN_TOKEN,
        &gif(4, 16),
        Some(&json!({"client_ref": "once"})),
    )
    .await;
    assert_eq!(ok.status(), StatusCode::CREATED);
    let (status, message) = error(
        upload(
            &app,
            id,
            ADMIN_TOKEN,
            &gif(5, 16),
            Some(&json!({"client_ref": "once"})),
        )
        .await,
    )
    .await;
    assert_eq!(status, StatusCode::CONFLICT);
    assert!(message.contains("once"), "{message}");

    let experiment: Value = app
        .get_json(&format!("/api/v1/experiments/{id}"), Some(ADMIN_TOKEN))
        .await;
    assert_eq!(
        experiment["tasks_open"], 0,
        "one good segment, nothing to pair it with"
    );
    let stored = app
        .store()
        .sample_segments(clicker::domain::ExperimentId(id), 100)
        .await
        .unwrap();
    assert_eq!(stored.len(), 1, "refused uploads left no rows");
}

#[tokio::test]
async fn videos_are_stored_as_sent_and_served_to_the_player_with_their_format() {
    let app = TestApp::spawn().await;
    let id = external_experiment(&app, "videos", json!({})).await;
    let meta = json!({"frames": 10, "fps": 10.0, "width": 64, "height": 48});
    for (file, ext, mime) in [
        (
            &include_bytes!("fixtures/bars.webm")[..],
            "webm",
            "video/webm",
        ),
        (&include_bytes!("fixtures/bars.mp4")[..], "mp4", "video/mp4"),
    ] {
        let response = upload(&app, id, ADMIN_TOKEN, file, Some(&meta)).await;
        assert_eq!(response.status(), StatusCode::CREATED);
        let body: Value = response.json().await.unwrap();
        let url = body["clip_url"].as_str().unwrap();
        assert!(url.ends_with(&format!(".{ext}")), "{url}");
        let served = app.get(url, None).await;
        assert_eq!(served.status(), StatusCode::OK);
        assert_eq!(served.headers()["content-type"], mime);
        assert_eq!(
            &served.bytes().await.unwrap()[..],
            file,
            "kept byte for byte"
        );
        // Safari plays a video only from a server that answers byte ranges.
        let part = app
            .http
            .get(format!("{}{url}", app.url))
            .header("range", "bytes=4-19")
            .send()
            .await
            .unwrap();
        assert_eq!(part.status(), StatusCode::PARTIAL_CONTENT, "{url}");
        assert_eq!(
            part.headers()["content-range"].to_str().unwrap(),
            format!("bytes 4-19/{}", file.len())
        );
        assert_eq!(part.headers()["content-type"], mime);
        assert!(part.headers().contains_key("etag"));
        assert_eq!(&part.bytes().await.unwrap()[..], &file[4..20]);
    }
    let trainer = app.new_trainer("t").await;
    let task: Value = app
        .get_json(
            &format!("/api/v1/tasks/next?experiment={id}"),
            Some(&trainer),
        )
        .await;
    let formats: Vec<&str> = task["clips"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["format"].as_str().unwrap())
        .collect();
    assert_eq!(formats.len(), 2);
    assert!(
        formats.iter().all(|f| *f == "webm" || *f == "mp4"),
        "{formats:?}"
    );
}

/// The status and error message of a refused request.
async fn refusal(response: reqwest::Response) -> (StatusCode, String) {
    let status = response.status();
    let body: Value = response.json().await.unwrap_or(Value::Null);
    (
        status,
        body["error"]["message"].as_str().unwrap_or("").to_string(),
    )
}

#[tokio::test]
async fn a_client_uploads_clips_for_watch_and_pulls_back_the_presses_on_their_frames() {
    let app = TestApp::spawn_with(|c| c.start_workers = true).await;
    let id = external_experiment(&app, "my-robot-tamer", json!({"feedback": "evaluative"})).await;
    let actions: Vec<Vec<f32>> = (0..30).map(|i| vec![(i % 3) as f32]).collect();
    let response = app
        .upload_clip(
            id,
            "watch-clips",
            ADMIN_TOKEN,
            &gif(30, 48),
            Some(&json!({"client_ref": "run1-ep3", "actions": actions})),
        )
        .await;
    assert_eq!(response.status(), StatusCode::CREATED);
    let uploaded: Value = response.json().await.unwrap();
    assert_eq!(uploaded["frames"], 30);
    assert_eq!(uploaded["fps"], 25.0, "the GIF's own 40 ms delay");
    assert_eq!(uploaded["client_ref"], "run1-ep3");
    let clip_id = uploaded["clip_id"].as_i64().expect("clip id");

    // A trainer is handed the clip on /watch like one of the built-in agent's, with the
    // experiment's words, and its filmstrip is served.
    let trainer = app.new_trainer("crowd").await;
    let clip: Value = app
        .get_json(
            &format!("/api/v1/watch/next?experiment={id}"),
            Some(&trainer),
        )
        .await;
    assert_eq!(clip["clip_id"].as_i64(), Some(clip_id));
    assert_eq!(clip["frames"], 30);
    assert_eq!(clip["fps"], 25.0);
    assert_eq!(clip["segments"].as_array().map(Vec::len), Some(1));
    assert_eq!(clip["segments"][0]["segment_id"], uploaded["segment_id"]);
    let words: Vec<&str> = clip["vocabulary"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|w| w["word"].as_str())
        .collect();
    assert_eq!(words, ["good", "bad"]);
    let strip = app
        .get(clip["segments"][0]["clip_url"].as_str().unwrap(), None)
        .await;
    assert_eq!(strip.status(), StatusCode::OK);
    let strip = image::load_from_memory(&strip.bytes().await.unwrap()).unwrap();
    let columns = clip["segments"][0]["columns"].as_u64().unwrap() as u32;
    assert_eq!(strip.width(), columns * 48);

    let pressed = app
        .post_json(
            &format!("/api/v1/watch/{clip_id}/presses"),
            Some(&trainer),
            &json!({"presses": [
                {"id": "p1", "frame": 7, "word": "good", "display_fps": 25.0},
                {"id": "p2", "frame": 21, "word": "bad", "display_fps": 12.5},
            ], "frames_watched": 30}),
        )
        .await;
    assert_eq!(pressed.status(), StatusCode::OK);
    let receipt: Value = pressed.json().await.unwrap();
    assert_eq!(receipt["accepted"], 2);

    // The client reads the presses back: the clip it uploaded, the frame, the value.
    let presses: Value = app
        .get_json(
            &format!("/api/v1/experiments/{id}/presses"),
            Some(ADMIN_TOKEN),
        )
        .await;
    let got: Vec<(i64, i64, f64)> = presses["presses"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                p["clip_id"].as_i64().unwrap(),
                p["frame"].as_i64().unwrap(),
                p["value"].as_f64().unwrap(),
            )
        })
        .collect();
    assert_eq!(got, [(clip_id, 7, 1.0), (clip_id, 21, -1.0)]);

    // Watched, the clip is not handed to that trainer again; a newer upload is.
    let none = app
        .get(
            &format!("/api/v1/watch/next?experiment={id}"),
            Some(&trainer),
        )
        .await;
    assert_eq!(none.status(), StatusCode::NO_CONTENT);
    let second = app
        .upload_clip(id, "watch-clips", ADMIN_TOKEN, &gif(12, 48), None)
        .await;
    assert_eq!(second.status(), StatusCode::CREATED);
    let second: Value = second.json().await.unwrap();
    let next: Value = app
        .get_json(
            &format!("/api/v1/watch/next?experiment={id}"),
            Some(&trainer),
        )
        .await;
    assert_eq!(next["clip_id"], second["clip_id"]);
    assert_no_simulation_runs(&app, id);
}

#[tokio::test]
async fn the_presses_api_tells_a_client_which_frames_each_press_credits() {
    let app = TestApp::spawn().await;
    // A press credits the frames shown 1.0 to 0.2 s before it, alike.
    let id = external_experiment(
        &app,
        "credited",
        json!({"feedback": "evaluative",
               "evaluative": {"credit_from_s": 1.0, "credit_to_s": 0.2}}),
    )
    .await;
    let mut clips = Vec::new();
    for frames in [20, 12] {
        let response = app
            .upload_clip(id, "watch-clips", ADMIN_TOKEN, &gif(frames, 32), None)
            .await;
        assert_eq!(response.status(), StatusCode::CREATED);
        let body: Value = response.json().await.unwrap();
        clips.push(body["clip_id"].as_i64().expect("clip id"));
    }
    let (first, second) = (clips[0], clips[1]);
    let trainer = app.new_trainer("crowd").await;
    let pressed = app
        .post_json(
            &format!("/api/v1/watch/{second}/presses"),
            Some(&trainer),
            &json!({"presses": [
                // Frame 3 at 10 frames/s, right after the first clip played to its end:
                // frames 13-21 of the 32 seen in a row, i.e. the first clip's 13-19 and
                // this one's 0-1, nine frames of 1/9 each.
                {"id": "a", "frame": 3, "word": "good", "display_fps": 10.0, "after_clip": first},
                // Frame 11 slowed to 5 frames/s: frames 6-10 of this clip, 1/5 each.
                {"id": "b", "frame": 11, "word": "bad", "display_fps": 5.0},
                // Frame 1 at 10 frames/s with nothing before it: too early to credit any.
                {"id": "c", "frame": 1, "word": "good", "display_fps": 10.0},
            ], "frames_watched": 12}),
        )
        .await;
    assert_eq!(pressed.status(), StatusCode::OK);

    let page: Value = app
        .get_json(
            &format!("/api/v1/experiments/{id}/presses?credit=true"),
            Some(ADMIN_TOKEN),
        )
        .await;
    assert_eq!(
        page["credit_window"],
        json!({"from_s": 1.0, "to_s": 0.2, "shape": {"kind": "uniform"}})
    );
    let credit: Vec<Vec<(i64, u64, f64)>> = page["presses"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            p["credit"]
                .as_array()
                .expect("credit asked for")
                .iter()
                .map(|c| {
                    (
                        c["clip_id"].as_i64().unwrap(),
                        c["frame"].as_u64().unwrap(),
                        c["weight"].as_f64().unwrap(),
                    )
                })
                .collect()
        })
        .collect();
    let frames =
        |c: &[(i64, u64, f64)]| c.iter().map(|(clip, f, _)| (*clip, *f)).collect::<Vec<_>>();
    let expected_a: Vec<(i64, u64)> = (13..20)
        .map(|f| (first, f))
        .chain((0..2).map(|f| (second, f)))
        .collect();
    assert_eq!(frames(&credit[0]), expected_a);
    assert!(credit[0]
        .iter()
        .all(|(_, _, w)| (w - 1.0 / 9.0).abs() < 1e-6));
    assert_eq!(
        frames(&credit[1]),
        (6..11).map(|f| (second, f)).collect::<Vec<_>>()
    );
    assert!(credit[1].iter().all(|(_, _, w)| (w - 0.2).abs() < 1e-6));
    assert!(credit[2].is_empty(), "{:?}", credit[2]);

    // Unasked, the presses come as before: no credit, no window.
    let plain: Value = app
        .get_json(
            &format!("/api/v1/experiments/{id}/presses"),
            Some(ADMIN_TOKEN),
        )
        .await;
    assert!(plain.get("credit_window").is_none());
    assert!(plain["presses"][0].get("credit").is_none());
    let bad = app
        .get(
            &format!("/api/v1/experiments/{id}/presses?credit=yes"),
            Some(ADMIN_TOKEN),
        )
        .await;
    let (status, message) = refusal(bad).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert!(message.contains("credit"), "{message}");
}

#[tokio::test]
async fn watch_clip_uploads_that_cannot_be_watched_get_clear_4xx_and_store_nothing() {
    let app = TestApp::spawn().await;
    let watched = external_experiment(&app, "watched", json!({"feedback": "evaluative"})).await;
    let pairs_only = external_experiment(&app, "pairs-only", json!({})).await;
    let watch_upload = |experiment: i64, clip: Vec<u8>, meta: Option<Value>| {
        let app = &app;
        async move {
            refusal(
                app.upload_clip(experiment, "watch-clips", ADMIN_TOKEN, &clip, meta.as_ref())
                    .await,
            )
            .await
        }
    };

    let (status, message) = watch_upload(pairs_only, gif(8, 16), None).await;
    assert_eq!(status, StatusCode::CONFLICT);
    assert!(message.contains("\"evaluative\""), "{message}");

    let (status, message) = watch_upload(1, gif(8, 16), None).await;
    assert_eq!(status, StatusCode::CONFLICT, "{message}");
    assert!(message.contains("built-in"), "{message}");

    let webm = include_bytes!("fixtures/bars.webm").to_vec();
    let meta = json!({"frames": 10, "fps": 10.0, "width": 64, "height": 48});
    let (status, message) = watch_upload(watched, webm, Some(meta)).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(message.contains("GIF or a PNG filmstrip"), "{message}");

    let (status, message) = watch_upload(watched, gif(8, 16), Some(json!({"pair_with": 1}))).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(message.contains("not paired"), "{message}");

    let (status, message) =
        watch_upload(watched, gif(8, 16), Some(json!({"actions": [[1.0]]}))).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(message.contains("one row per frame"), "{message}");

    let trainer = app.new_trainer("t").await;
    let unauthorised = app
        .upload_clip(watched, "watch-clips", &trainer, &gif(8, 16), None)
        .await;
    assert_eq!(unauthorised.status(), StatusCode::FORBIDDEN);

    let ok = app
        .upload_clip(
            watched,
            "watch-clips",
            ADMIN_TOKEN,
            &gif(8, 16),
            Some(&json!({"client_ref": "once"})),
        )
        .await;
    assert_eq!(ok.status(), StatusCode::CREATED);
    let (status, message) =
        watch_upload(watched, gif(9, 16), Some(json!({"client_ref": "once"}))).await;
    assert_eq!(status, StatusCode::CONFLICT);
    assert!(message.contains("client_ref"), "{message}");

    // Only the one accepted upload made rows.
    let store = app.store();
    let experiment = clicker::domain::ExperimentId(watched);
    assert_eq!(store.count_watch_clips(experiment).await.unwrap(), 1);
    assert_eq!(store.segment_ids(experiment, 100).await.unwrap().len(), 1);

    // The client trains its own policy: settings for Clicker's learner are refused.
    let response = app
        .post_json(
            "/api/v1/experiments",
            Some(ADMIN_TOKEN),
            &json!({"name": "first", "env": "external",
                    "config": {"feedback": "both", "evaluative": {"presses_first": 40}}}),
        )
        .await;
    let (status, message) = refusal(response).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(message.contains("presses_first"), "{message}");
    let response = app
        .post_json(
            "/api/v1/experiments",
            Some(ADMIN_TOKEN),
            &json!({"name": "budgeted", "env": "external", "config": {"total_timesteps": 1000}}),
        )
        .await;
    let (status, message) = refusal(response).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(message.contains("total_timesteps"), "{message}");
}

#[tokio::test]
async fn with_both_kinds_the_clips_uploaded_for_watch_are_never_paired() {
    let app = TestApp::spawn().await;
    let id = external_experiment(&app, "both", json!({"feedback": "both", "redundancy": 1})).await;
    let watch: Value = app
        .upload_clip(id, "watch-clips", ADMIN_TOKEN, &gif(20, 16), None)
        .await
        .json()
        .await
        .unwrap();
    let watch_segment = watch["segment_id"].as_i64().unwrap();

    // The first pair segment has no partner: the watch clip's segment is not one.
    let first: Value = upload(&app, id, ADMIN_TOKEN, &gif(6, 16), None)
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(
        first["task_ids"].as_array().map(Vec::len),
        Some(0),
        "{first}"
    );
    for _ in 0..5 {
        let next: Value = upload(&app, id, ADMIN_TOKEN, &gif(6, 16), None)
            .await
            .json()
            .await
            .unwrap();
        assert_eq!(next["task_ids"].as_array().map(Vec::len), Some(1), "{next}");
    }
    // Every pair a trainer is handed is of two pair segments.
    let trainer = app.new_trainer("t").await;
    for _ in 0..5 {
        let task: Value = app
            .get_json(
                &format!("/api/v1/tasks/next?experiment={id}"),
                Some(&trainer),
            )
            .await;
        for clip in task["clips"].as_array().unwrap() {
            assert_ne!(clip["segment_id"].as_i64(), Some(watch_segment), "{task}");
        }
        let labelled = app
            .post_json(
                &format!("/api/v1/tasks/{}/label", task["id"]),
                Some(&trainer),
                &json!({"choice": "left"}),
            )
            .await;
        assert_eq!(labelled.status(), StatusCode::CREATED);
    }
    let (status, message) = refusal(
        upload(
            &app,
            id,
            ADMIN_TOKEN,
            &gif(6, 16),
            Some(&json!({"pair_with": watch_segment})),
        )
        .await,
    )
    .await;
    assert_eq!(status, StatusCode::CONFLICT);
    assert!(message.contains("/watch"), "{message}");
    let (status, message) = refusal(
        app.post_json(
            &format!("/api/v1/experiments/{id}/pairs"),
            Some(ADMIN_TOKEN),
            &json!({"left_segment_id": watch_segment,
                    "right_segment_id": first["segment_id"]}),
        )
        .await,
    )
    .await;
    assert_eq!(status, StatusCode::CONFLICT);
    assert!(message.contains("/watch"), "{message}");
}

#[tokio::test]
async fn past_its_disk_budget_the_clip_cache_drops_drawable_clips_and_never_an_upload() {
    let app = TestApp::spawn().await;
    let external = external_experiment(&app, "uploads", json!({})).await;
    let meta = json!({"frames": 4, "fps": 10.0, "width": 32, "height": 24});
    let response = upload(
        &app,
        external,
        ADMIN_TOKEN,
        &filmstrip(2, 2, 32, 24),
        Some(&meta),
    )
    .await;
    assert_eq!(response.status(), StatusCode::CREATED);
    let body: Value = response.json().await.unwrap();
    let uploaded = body["clip_url"].as_str().unwrap().to_string();
    let uploaded_key = uploaded
        .trim_start_matches("/clips/")
        .trim_end_matches(".png");
    // The upload is the oldest file, so the first one the pruning would take.
    tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    let builtin = app
        .experiment_with("drawn", clicker::config::FeedbackMode::Evaluative)
        .await;
    let (clip, _) = app.seed_watch_clip(builtin, 2, 10.0).await;
    let store = app.store();
    let row = store.watch_clip(clip).await.unwrap().unwrap();
    let mut drawn = Vec::new();
    for id in &row.segment_ids {
        let key = store.segment(*id).await.unwrap().unwrap().clip_key;
        let bytes = app
            .get(&format!("/clips/{key}.png"), None)
            .await
            .bytes()
            .await
            .unwrap();
        drawn.push((key, bytes));
    }
    let clips = app.app.state.clips.clone();

    let untouched = clicker::http::clips::prune(store, &clips, 0).await.unwrap();
    assert_eq!(untouched.removed, 0, "no budget, no pruning");
    let roomy = clicker::http::clips::prune(store, &clips, 1 << 30)
        .await
        .unwrap();
    assert_eq!(roomy.removed, 0, "within the budget nothing goes");

    let pruned = clicker::http::clips::prune(store, &clips, 1).await.unwrap();
    assert_eq!(pruned.removed, drawn.len(), "{pruned:?}");
    assert!(
        clips.exists(uploaded_key, "png"),
        "a client's upload is never deleted"
    );
    assert_eq!(
        pruned.kept_bytes,
        app.get(&uploaded, None).await.bytes().await.unwrap().len() as u64,
        "only the upload is left"
    );
    for (key, bytes) in &drawn {
        assert!(!clips.exists(key, "png"));
        let again = app.get(&format!("/clips/{key}.png"), None).await;
        assert_eq!(again.status(), StatusCode::OK);
        assert_eq!(
            &again.bytes().await.unwrap(),
            bytes,
            "drawn again byte for byte"
        );
    }

    // A restore without clips/: the start-up check counts the upload, and only it, missing
    // (the built-in experiment's clips are drawn again, so they are never counted).
    let counted = |missing| {
        vec![clicker::http::clips::MissingUploads {
            experiment: clicker::domain::ExperimentId(external),
            uploaded: 1,
            missing,
        }]
    };
    let missing = clicker::http::clips::missing_uploads(store, &clips).await;
    assert_eq!(missing.unwrap(), counted(0));
    for (key, _) in &drawn {
        clips.remove(key, "png").unwrap();
    }
    clips.remove(uploaded_key, "png").unwrap();
    let missing = clicker::http::clips::missing_uploads(store, &clips).await;
    assert_eq!(missing.unwrap(), counted(1));
}

/// Queues the pair `left`–`right` of `experiment`: the status and the answer.
async fn queue_pair(
    app: &TestApp,
    experiment: i64,
    left: i64,
    right: i64,
    priority: Option<f64>,
) -> (StatusCode, Value) {
    let mut body = json!({"left_segment_id": left, "right_segment_id": right});
    if let Some(p) = priority {
        body["priority"] = p.into();
    }
    let response = app
        .post_json(
            &format!("/api/v1/experiments/{experiment}/pairs"),
            Some(ADMIN_TOKEN),
            &body,
        )
        .await;
    (response.status(), response.json().await.unwrap())
}

/// Uploads a 4-frame GIF with `meta`; its segment id.
/// Uploads `2 × pairs` segments and queues them as that many pairs; the segment ids.
async fn queued_pairs(app: &TestApp, experiment: i64, pairs: usize) -> Vec<i64> {
    let mut s = Vec::new();
    for _ in 0..2 * pairs {
        s.push(upload_segment(app, experiment, json!({})).await);
    }
    for pair in s.chunks(2) {
        let (status, _) = queue_pair(app, experiment, pair[0], pair[1], None).await;
        assert_eq!(status, StatusCode::CREATED);
    }
    s
}

async fn upload_segment(app: &TestApp, experiment: i64, meta: Value) -> i64 {
    let response = upload(app, experiment, ADMIN_TOKEN, &gif(4, 16), Some(&meta)).await;
    assert_eq!(response.status(), StatusCode::CREATED);
    let body: Value = response.json().await.unwrap();
    body["segment_id"].as_i64().expect("segment id")
}

#[tokio::test]
async fn a_pair_queued_again_is_the_same_task_so_a_retried_request_asks_nobody_twice() {
    let app = TestApp::spawn().await;
    let id = external_experiment(
        &app,
        "retrying",
        json!({"pairing": "client", "redundancy": 1}),
    )
    .await;
    let mut s = Vec::new();
    for i in 0..4 {
        s.push(upload_segment(&app, id, json!({"client_ref": format!("s{i}")})).await);
    }
    let (status, first) = queue_pair(&app, id, s[0], s[1], Some(1.0)).await;
    assert_eq!(status, StatusCode::CREATED);
    assert_eq!(first["created"], true);
    let (status, other) = queue_pair(&app, id, s[2], s[3], Some(2.0)).await;
    assert_eq!(status, StatusCode::CREATED);

    // The same two segments, in the other order and with a new priority: the same task.
    let (status, again) = queue_pair(&app, id, s[1], s[0], Some(5.0)).await;
    assert_eq!(status, StatusCode::OK, "{again}");
    assert_eq!(again["created"], false);
    assert_eq!(again["task_id"], first["task_id"]);
    let (status, unchanged) = queue_pair(&app, id, s[0], s[1], None).await;
    assert_eq!(
        (status, &unchanged["task_id"]),
        (StatusCode::OK, &first["task_id"])
    );

    let trainer = app.new_trainer("t").await;
    let mut handed = Vec::new();
    loop {
        let response = app
            .get(
                &format!("/api/v1/tasks/next?experiment={id}"),
                Some(&trainer),
            )
            .await;
        if response.status() == StatusCode::NO_CONTENT {
            break;
        }
        let task: Value = response.json().await.unwrap();
        let labelled = app
            .post_json(
                &format!("/api/v1/tasks/{}/label", task["id"]),
                Some(&trainer),
                &json!({"choice": "left"}),
            )
            .await;
        assert_eq!(labelled.status(), StatusCode::CREATED);
        handed.push(task["id"].clone());
        assert!(handed.len() <= 2, "a pair was handed out twice: {handed:?}");
    }
    assert_eq!(
        handed,
        vec![first["task_id"].clone(), other["task_id"].clone()],
        "the second request raised the first pair's priority above the other's, and made no copy"
    );
}

#[tokio::test]
async fn true_returns_are_null_for_client_segments_unless_the_client_sends_true_rewards() {
    let app = TestApp::spawn().await;
    let id =
        external_experiment(&app, "truth", json!({"pairing": "client", "redundancy": 1})).await;
    let unknown = upload_segment(&app, id, json!({})).await;
    let known = upload_segment(&app, id, json!({"true_rewards": [1.0, 0.5, 0.5, 2.0]})).await;
    let (_, task) = queue_pair(&app, id, unknown, known, None).await;
    let task = task["task_id"].as_i64().unwrap();

    let segment = |s: i64| {
        let app = &app;
        async move {
            app.get(&format!("/api/v1/segments/{s}"), Some(ADMIN_TOKEN))
                .await
                .json::<Value>()
                .await
                .unwrap()
        }
    };
    let (a, b) = (segment(unknown).await, segment(known).await);
    assert_eq!(a["true_return"], Value::Null, "{a}");
    assert_eq!(a["true_rewards"], Value::Null);
    assert_eq!(b["true_return"], 4.0);
    assert_eq!(b["true_rewards"], json!([1.0, 0.5, 0.5, 2.0]));

    let truth: Value = app
        .get_json(&format!("/api/v1/tasks/{task}/truth"), Some(ADMIN_TOKEN))
        .await;
    let mut returns = [truth["left_return"].clone(), truth["right_return"].clone()];
    returns.sort_by_key(|r| r.is_null());
    assert_eq!(returns, [json!(4.0), Value::Null], "{truth}");

    let trainer = app.new_trainer("t").await;
    let labelled = app
        .post_json(
            &format!("/api/v1/tasks/{task}/label"),
            Some(&trainer),
            &json!({"choice": "right"}),
        )
        .await;
    assert_eq!(labelled.status(), StatusCode::CREATED);
    let labels: Value = app
        .get_json(
            &format!("/api/v1/experiments/{id}/labels"),
            Some(ADMIN_TOKEN),
        )
        .await;
    let label = &labels["labels"][0];
    let side = |s: i64| {
        if label["left_segment_id"] == s {
            label["left_true_return"].clone()
        } else {
            label["right_true_return"].clone()
        }
    };
    assert_eq!(
        (side(unknown), side(known)),
        (Value::Null, json!(4.0)),
        "{label}"
    );

    let mut csv = Vec::new();
    clicker::export::write_labels(
        app.store(),
        clicker::domain::ExperimentId(id),
        clicker::export::ExportFormat::Csv,
        100,
        &mut csv,
    )
    .await
    .unwrap();
    let csv = String::from_utf8(csv).unwrap();
    let row = csv.lines().nth(1).expect("one label");
    let cells: Vec<&str> = row.split(',').collect();
    let (left, right) = (cells[10], cells[11]);
    assert!(
        (left.is_empty() && right == "4") || (left == "4" && right.is_empty()),
        "an unknown true return is an empty cell, not 0: {row}"
    );

    let clips: Value = app
        .get_json(
            &format!("/api/v1/experiments/{id}/clips"),
            Some(ADMIN_TOKEN),
        )
        .await;
    let returns: Vec<&Value> = clips["clips"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| &c["true_return"])
        .collect();
    assert_eq!(returns, [&json!(4.0), &Value::Null], "{clips}");
}

#[tokio::test]
async fn the_clips_api_names_each_uploads_own_files_and_a_gif_only_where_there_is_one() {
    let app = TestApp::spawn().await;
    let id = external_experiment(&app, "formats", json!({"pairing": "client"})).await;
    let gif_segment = upload_segment(&app, id, json!({})).await;
    let strip = upload(
        &app,
        id,
        ADMIN_TOKEN,
        &filmstrip(2, 2, 32, 24),
        Some(&json!({"frames": 4, "columns": 2, "fps": 10.0})),
    )
    .await;
    assert_eq!(strip.status(), StatusCode::CREATED);
    let video = upload(
        &app,
        id,
        ADMIN_TOKEN,
        include_bytes!("fixtures/bars.webm"),
        Some(&json!({"frames": 10, "fps": 10.0, "width": 64, "height": 48})),
    )
    .await;
    assert_eq!(video.status(), StatusCode::CREATED);
    let video: Value = video.json().await.unwrap();

    let clips: Value = app
        .get_json(
            &format!("/api/v1/experiments/{id}/clips"),
            Some(ADMIN_TOKEN),
        )
        .await;
    let clips = clips["clips"].as_array().unwrap();
    assert_eq!(clips.len(), 3);
    for clip in clips {
        let url = clip["url"].as_str().unwrap();
        assert_eq!(app.get(url, None).await.status(), StatusCode::OK, "{clip}");
        match clip["gif_url"].as_str() {
            Some(gif) => {
                assert_eq!(clip["segment_id"], gif_segment, "{clip}");
                assert_eq!(app.get(gif, None).await.status(), StatusCode::OK);
            }
            None => assert_ne!(clip["segment_id"], gif_segment, "{clip}"),
        }
    }
    let served: Value = app
        .get_json(
            &format!("/api/v1/segments/{}", video["segment_id"]),
            Some(ADMIN_TOKEN),
        )
        .await;
    assert_eq!(
        served["clip_url"], video["clip_url"],
        "the video, not a .png"
    );

    // A trainer's task names the same files: a GIF for the GIF upload, none for the video.
    let video_segment = video["segment_id"].as_i64().unwrap();
    let (status, _) = queue_pair(&app, id, gif_segment, video_segment, None).await;
    assert_eq!(status, StatusCode::CREATED);
    let trainer = app.new_trainer("crowd").await;
    let task: Value = app
        .get_json(
            &format!("/api/v1/tasks/next?experiment={id}"),
            Some(&trainer),
        )
        .await;
    let clips = task["clips"].as_array().unwrap();
    assert_eq!(clips[0]["segment_id"], gif_segment);
    let gif = clips[0]["gif_url"].as_str().expect("the GIF upload's GIF");
    assert_eq!(app.get(gif, None).await.status(), StatusCode::OK);
    assert_eq!(clips[1]["gif_url"], Value::Null, "{task}");
    assert_eq!(clips[1]["url"], video["clip_url"]);
}

#[tokio::test]
async fn the_pair_oracle_labels_a_clients_pairs_by_the_true_rewards_it_sent() {
    let app = TestApp::spawn().await;
    let id = external_experiment(
        &app,
        "tested-integration",
        json!({"pairing": "client", "redundancy": 1, "total_labels": 3}),
    )
    .await;
    let mut s = Vec::new();
    for reward in [0.0, 1.0, 2.0, 3.0] {
        s.push(upload_segment(&app, id, json!({"true_rewards": vec![reward; 4]})).await);
    }
    for (left, right) in [(s[0], s[1]), (s[3], s[2]), (s[1], s[3])] {
        let (status, _) = queue_pair(&app, id, left, right, None).await;
        assert_eq!(status, StatusCode::CREATED);
    }
    let report = app.pair_oracle_until_it_stops(id, 3).await;
    assert_eq!(report.labels, 3);
    let labels: Value = app
        .get_json(
            &format!("/api/v1/experiments/{id}/labels"),
            Some(ADMIN_TOKEN),
        )
        .await;
    for label in labels["labels"].as_array().unwrap() {
        let (l, r) = (
            label["left_true_return"].as_f64().unwrap(),
            label["right_true_return"].as_f64().unwrap(),
        );
        let wanted = if l > r { "left" } else { "right" };
        assert_eq!(label["choice"], wanted, "{label}");
    }
}

#[tokio::test]
async fn a_withdrawn_pair_is_handed_to_nobody_new_and_a_trainer_holding_it_may_still_answer() {
    let app = TestApp::spawn().await;
    let id = external_experiment(
        &app,
        "moving-on",
        json!({"pairing": "client", "redundancy": 2}),
    )
    .await;
    let mut s = Vec::new();
    for _ in 0..4 {
        s.push(upload_segment(&app, id, json!({})).await);
    }
    let (_, stale) = queue_pair(&app, id, s[0], s[1], Some(9.0)).await;
    let (_, fresh) = queue_pair(&app, id, s[2], s[3], Some(1.0)).await;
    let (stale, fresh) = (stale["task_id"].clone(), fresh["task_id"].clone());

    let next = |token: String| {
        let app = &app;
        async move {
            let response = app
                .get(&format!("/api/v1/tasks/next?experiment={id}"), Some(&token))
                .await;
            if response.status() == StatusCode::NO_CONTENT {
                return Value::Null;
            }
            response.json::<Value>().await.unwrap()["id"].clone()
        }
    };
    let holder = app.new_trainer("holder").await;
    assert_eq!(
        next(holder.clone()).await,
        stale,
        "the higher priority first"
    );

    let withdraw = |task: Value, token: String| {
        let app = &app;
        async move {
            let response = app
                .post_json(
                    &format!("/api/v1/tasks/{task}/withdraw"),
                    Some(&token),
                    &json!({}),
                )
                .await;
            let status = response.status();
            (
                status,
                response.json::<Value>().await.unwrap_or(Value::Null),
            )
        }
    };
    let (status, _) = withdraw(stale.clone(), holder.clone()).await;
    assert_eq!(status, StatusCode::FORBIDDEN, "trainers cannot withdraw");
    let (status, body) = withdraw(stale.clone(), ADMIN_TOKEN.to_string()).await;
    assert_eq!(status, StatusCode::OK, "{body}");
    assert_eq!(body["labels"], 0);

    let newcomer = app.new_trainer("newcomer").await;
    assert_eq!(
        next(newcomer.clone()).await,
        fresh,
        "nobody new is handed it"
    );
    let labelled = app
        .post_json(
            &format!("/api/v1/tasks/{stale}/label"),
            Some(&holder),
            &json!({"choice": "left"}),
        )
        .await;
    assert_eq!(
        labelled.status(),
        StatusCode::CREATED,
        "the trainer who held it still answers"
    );
    let experiment: Value = app
        .get_json(&format!("/api/v1/experiments/{id}"), Some(ADMIN_TOKEN))
        .await;
    assert_eq!(experiment["tasks_open"], 1, "only the fresh pair is open");

    let (status, again) = withdraw(stale.clone(), ADMIN_TOKEN.to_string()).await;
    assert_eq!((status, &again["labels"]), (StatusCode::OK, &json!(1)));
    let (status, _) = withdraw(json!(99_999), ADMIN_TOKEN.to_string()).await;
    assert_eq!(status, StatusCode::NOT_FOUND);
}

/// `n` new trainers each ask for a task of `experiment` and label what they get; how many
/// were handed one.
async fn trainers_handed_a_task(app: &TestApp, experiment: i64, n: usize) -> usize {
    let mut handed = 0;
    for i in 0..n {
        let token = app.new_trainer(&format!("crowd {i}")).await;
        let next = app
            .get(
                &format!("/api/v1/tasks/next?experiment={experiment}"),
                Some(&token),
            )
            .await;
        if next.status() != StatusCode::OK {
            continue;
        }
        let task: Value = next.json().await.unwrap();
        let labelled = app
            .post_json(
                &format!("/api/v1/tasks/{}/label", task["id"]),
                Some(&token),
                &json!({"choice": "left"}),
            )
            .await;
        assert_eq!(labelled.status(), StatusCode::CREATED);
        handed += 1;
    }
    handed
}

#[tokio::test]
async fn gold_and_plain_again_keeps_a_pairs_redundancy_and_queueing_a_withdrawn_pair_reopens_it() {
    let app = TestApp::spawn().await;
    let id = external_experiment(
        &app,
        "toggled",
        json!({"pairing": "client", "redundancy": 2}),
    )
    .await;
    let mut s = Vec::new();
    for _ in 0..4 {
        s.push(upload_segment(&app, id, json!({})).await);
    }
    let gold = |task: Value, answer: Value| {
        let app = &app;
        async move {
            let response = app
                .post_json(
                    &format!("/api/v1/tasks/{task}/gold"),
                    Some(ADMIN_TOKEN),
                    &json!({ "answer": answer }),
                )
                .await;
            assert_eq!(response.status(), StatusCode::OK);
        }
    };
    let (_, first) = queue_pair(&app, id, s[0], s[1], None).await;
    gold(first["task_id"].clone(), json!("left")).await;
    gold(first["task_id"].clone(), Value::Null).await;
    assert_eq!(
        trainers_handed_a_task(&app, id, 5).await,
        2,
        "plain again, it takes its two labels, not ten"
    );

    let (_, second) = queue_pair(&app, id, s[2], s[3], None).await;
    let task = second["task_id"].clone();
    let withdrawn = app
        .post_json(
            &format!("/api/v1/tasks/{task}/withdraw"),
            Some(ADMIN_TOKEN),
            &json!({}),
        )
        .await;
    assert_eq!(withdrawn.status(), StatusCode::OK);
    gold(task.clone(), json!("right")).await;
    assert_eq!(
        trainers_handed_a_task(&app, id, 3).await,
        0,
        "withdrawn, then gold: still withdrawn"
    );
    gold(task.clone(), Value::Null).await;
    assert_eq!(
        trainers_handed_a_task(&app, id, 3).await,
        0,
        "withdrawn, gold and plain again: still withdrawn"
    );
    let (status, again) = queue_pair(&app, id, s[3], s[2], None).await;
    assert_eq!((status, &again["task_id"]), (StatusCode::OK, &task));
    assert_eq!(again["created"], false);
    assert_eq!(
        trainers_handed_a_task(&app, id, 3).await,
        2,
        "queued again, the withdrawn pair is reopened"
    );
}

/// Labels that come in while a client's experiment is paused (from trainers holding a
/// pair) may complete its budget: resumed, it reads finished, not running for good.
#[tokio::test]
async fn a_paused_client_experiment_whose_labels_came_in_is_finished_when_resumed() {
    let app = TestApp::spawn().await;
    let id = external_experiment(
        &app,
        "held",
        json!({"pairing": "client", "redundancy": 1, "total_labels": 2}),
    )
    .await;
    queued_pairs(&app, id, 2).await;
    let mut held = Vec::new();
    for name in ["a", "b"] {
        let token = app.new_trainer(name).await;
        let next = app
            .get(&format!("/api/v1/tasks/next?experiment={id}"), Some(&token))
            .await;
        assert_eq!(next.status(), StatusCode::OK);
        let task: Value = next.json().await.unwrap();
        held.push((token, task["id"].clone()));
    }
    let pause = format!("/api/v1/experiments/{id}/pause");
    assert_eq!(
        app.post_json(&pause, Some(ADMIN_TOKEN), &json!({}))
            .await
            .status(),
        StatusCode::OK
    );
    for (token, task) in &held {
        let labelled = app
            .post_json(
                &format!("/api/v1/tasks/{task}/label"),
                Some(token),
                &json!({"choice": "left"}),
            )
            .await;
        assert_eq!(labelled.status(), StatusCode::CREATED);
    }
    let resume = format!("/api/v1/experiments/{id}/resume");
    let resumed = app.post_json(&resume, Some(ADMIN_TOKEN), &json!({})).await;
    assert_eq!(resumed.status(), StatusCode::OK);
    let body: Value = resumed.json().await.unwrap();
    assert_eq!(body["status"], "finished", "{body}");
}

#[tokio::test]
async fn no_pair_is_handed_out_past_total_labels_nor_in_an_experiment_of_presses() {
    let app = TestApp::spawn().await;
    let id = external_experiment(
        &app,
        "budget",
        json!({"pairing": "client", "redundancy": 1, "total_labels": 2}),
    )
    .await;
    let s = queued_pairs(&app, id, 4).await;
    assert_eq!(
        trainers_handed_a_task(&app, id, 6).await,
        2,
        "four pairs queued, two labels asked for"
    );
    let late = app.new_trainer("late").await;
    let closed = app
        .get(&format!("/api/v1/tasks/next?experiment={id}"), Some(&late))
        .await;
    assert_eq!(closed.status(), StatusCode::CONFLICT);
    let body: Value = closed.json().await.unwrap();
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("all the 2 labels"),
        "{body}"
    );
    let refused = upload(&app, id, ADMIN_TOKEN, &gif(4, 16), Some(&json!({}))).await;
    assert_eq!(
        refused.status(),
        StatusCode::CONFLICT,
        "no segments past it"
    );
    let (status, _) = queue_pair(&app, id, s[0], s[2], None).await;
    assert_eq!(status, StatusCode::CONFLICT, "no pairs past it");
    // With no worker to finish it, the experiment reads finished once its labels are in,
    // and a raised budget opens it again.
    async fn status_of(app: &TestApp, id: i64) -> String {
        let path = format!("/api/v1/experiments/{id}");
        let body: Value = app
            .get(&path, Some(ADMIN_TOKEN))
            .await
            .json()
            .await
            .unwrap();
        body["status"].as_str().unwrap_or("").to_string()
    }
    assert_eq!(status_of(&app, id).await, "finished");
    let raised = app
        .patch_json(
            &format!("/api/v1/experiments/{id}"),
            &json!({"total_labels": 4}),
        )
        .await;
    assert_eq!(raised.status(), StatusCode::OK);
    assert_eq!(status_of(&app, id).await, "running");
    assert_eq!(
        trainers_handed_a_task(&app, id, 6).await,
        2,
        "two more labels"
    );
    assert_eq!(status_of(&app, id).await, "finished");

    let presses = external_experiment(&app, "presses", json!({"feedback": "evaluative"})).await;
    let refused = upload(&app, presses, ADMIN_TOKEN, &gif(4, 16), Some(&json!({}))).await;
    assert_eq!(refused.status(), StatusCode::CONFLICT);
    let body: Value = refused.json().await.unwrap();
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("takes good / bad presses only"),
        "{body}"
    );
}

#[tokio::test]
async fn a_client_token_reaches_its_own_experiments_client_routes_and_nothing_else() {
    let app = TestApp::spawn().await;
    let own = external_experiment(
        &app,
        "lab-robot",
        json!({"pairing": "client", "redundancy": 1}),
    )
    .await;
    let other = external_experiment(&app, "someone-else", json!({"pairing": "client"})).await;
    let made = app
        .post_json(
            &format!("/api/v1/experiments/{own}/client-tokens"),
            Some(ADMIN_TOKEN),
            &json!({"note": "robot 2"}),
        )
        .await;
    assert_eq!(made.status(), StatusCode::CREATED);
    let made: Value = made.json().await.unwrap();
    let client = made["token"]
        .as_str()
        .expect("the token, shown once")
        .to_string();
    let token_id = made["client_token"]["id"].as_i64().unwrap();

    // Its own experiment: uploads, pairs, withdrawal, gold, labels and presses.
    let mut s = Vec::new();
    for _ in 0..3 {
        let response = upload(&app, own, &client, &gif(4, 16), Some(&json!({}))).await;
        assert_eq!(response.status(), StatusCode::CREATED);
        s.push(
            response.json::<Value>().await.unwrap()["segment_id"]
                .as_i64()
                .unwrap(),
        );
    }
    let queued = app
        .post_json(
            &format!("/api/v1/experiments/{own}/pairs"),
            Some(&client),
            &json!({"left_segment_id": s[0], "right_segment_id": s[1]}),
        )
        .await;
    assert_eq!(queued.status(), StatusCode::CREATED);
    let task = queued.json::<Value>().await.unwrap()["task_id"].clone();
    for (route, body) in [
        (
            format!("/api/v1/tasks/{task}/gold"),
            json!({"answer": "left"}),
        ),
        (format!("/api/v1/tasks/{task}/withdraw"), json!({})),
    ] {
        let response = app.post_json(&route, Some(&client), &body).await;
        assert_eq!(response.status(), StatusCode::OK, "{route}");
    }
    for route in [
        format!("/api/v1/experiments/{own}/labels"),
        format!("/api/v1/experiments/{own}/presses"),
    ] {
        assert_eq!(
            app.get(&route, Some(&client)).await.status(),
            StatusCode::OK,
            "{route}"
        );
    }

    // Its experiment as the admin sees it (the queue, the config); others as anyone does.
    let seen: Value = app
        .get_json(&format!("/api/v1/experiments/{own}"), Some(&client))
        .await;
    assert_eq!(seen["tasks_open"], 0, "{seen}");
    assert_eq!(seen["config"]["pairing"], "client", "{seen}");
    let public: Value = app
        .get_json(&format!("/api/v1/experiments/{other}"), Some(&client))
        .await;
    assert_eq!(public["config"], Value::Null, "{public}");

    // Another experiment's client routes: 403, naming why; nothing stored there.
    let (status, message) = refusal(upload(&app, other, &client, &gif(4, 16), None).await).await;
    assert_eq!(status, StatusCode::FORBIDDEN);
    assert!(
        message.contains(&format!("experiment {own}'s")),
        "{message}"
    );
    let foreign_task = {
        let a = upload_segment(&app, other, json!({})).await;
        let b = upload_segment(&app, other, json!({})).await;
        queue_pair(&app, other, a, b, None).await.1["task_id"].clone()
    };
    for response in [
        app.get(
            &format!("/api/v1/experiments/{other}/labels"),
            Some(&client),
        )
        .await,
        app.post_json(
            &format!("/api/v1/tasks/{foreign_task}/withdraw"),
            Some(&client),
            &json!({}),
        )
        .await,
    ] {
        assert_eq!(response.status(), StatusCode::FORBIDDEN);
    }
    // Every admin route: 403 saying what a client token reaches.
    for response in [
        app.get("/api/v1/trainers", Some(&client)).await,
        app.get(
            &format!("/api/v1/experiments/{own}/trainers"),
            Some(&client),
        )
        .await,
        app.get(&format!("/api/v1/segments/{}", s[0]), Some(&client))
            .await,
        app.post_json(
            "/api/v1/experiments",
            Some(&client),
            &json!({"name": "mine now", "env": "external"}),
        )
        .await,
        app.post_json(
            &format!("/api/v1/experiments/{own}/client-tokens"),
            Some(&client),
            &json!({}),
        )
        .await,
    ] {
        let (status, message) = refusal(response).await;
        assert_eq!(status, StatusCode::FORBIDDEN);
        assert!(message.contains("client token reaches only"), "{message}");
    }
    let trainer = app.new_trainer("t").await;
    let response = app
        .post_json(
            &format!("/api/v1/experiments/{own}/client-tokens"),
            Some(&trainer),
            &json!({}),
        )
        .await;
    assert_eq!(
        response.status(),
        StatusCode::FORBIDDEN,
        "trainers cannot make them"
    );

    // Listed without the secret; revoked, it is refused from its next request on.
    let listed: Value = app
        .get_json(
            &format!("/api/v1/experiments/{own}/client-tokens"),
            Some(ADMIN_TOKEN),
        )
        .await;
    assert_eq!(listed["client_tokens"][0]["note"], "robot 2");
    assert!(!listed.to_string().contains(&client), "{listed}");
    let revoked = app
        .post_json(
            &format!("/api/v1/client-tokens/{token_id}/revoke"),
            Some(ADMIN_TOKEN),
            &json!({}),
        )
        .await;
    assert_eq!(revoked.status(), StatusCode::OK);
    let response = upload(&app, own, &client, &gif(4, 16), None).await;
    assert_eq!(response.status(), StatusCode::UNAUTHORIZED);
    let response = app.get("/api/v1/trainers", Some(&client)).await;
    assert_eq!(response.status(), StatusCode::UNAUTHORIZED);
    let stored = app
        .store()
        .sample_segments(clicker::domain::ExperimentId(own), 100)
        .await
        .unwrap();
    assert_eq!(stored.len(), 3, "refused uploads stored nothing");
}

#[tokio::test]
async fn with_no_pair_queued_a_trainer_is_told_the_clips_come_from_the_researchers_program() {
    let app = TestApp::spawn().await;
    let id = external_experiment(&app, "quiet", json!({"pairing": "client"})).await;
    let trainer = app.new_trainer("t").await;
    let response = app
        .get(
            &format!("/api/v1/tasks/next?experiment={id}"),
            Some(&trainer),
        )
        .await;
    assert_eq!(response.status(), StatusCode::NO_CONTENT);
    let why = response
        .headers()
        .get("x-clicker-waiting")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    assert!(why.contains("researcher's own program"), "{why:?}");
    // A built-in experiment's worker makes its pairs: nothing to explain there.
    let builtin = app
        .get("/api/v1/tasks/next?experiment=1", Some(&trainer))
        .await;
    assert!(builtin.headers().get("x-clicker-waiting").is_none());
}

#[tokio::test]
async fn an_upload_retried_with_its_client_ref_is_answered_with_what_was_stored() {
    let app = TestApp::spawn().await;
    let id = external_experiment(&app, "retries", json!({"redundancy": 1})).await;
    let first = upload(&app, id, ADMIN_TOKEN, &gif(6, 16), None).await;
    assert_eq!(first.status(), StatusCode::CREATED);
    let meta = json!({"client_ref": "ep7", "observations": vec![vec![0.25f32; 2]; 8]});
    let stored = upload(&app, id, ADMIN_TOKEN, &gif(8, 16), Some(&meta)).await;
    assert_eq!(stored.status(), StatusCode::CREATED);
    let stored: Value = stored.json().await.unwrap();
    assert_eq!(stored["task_ids"].as_array().unwrap().len(), 1, "{stored}");

    // The response was lost; the client sends the same upload again.
    let retry = upload(&app, id, ADMIN_TOKEN, &gif(8, 16), Some(&meta)).await;
    assert_eq!(retry.status(), StatusCode::OK);
    let retry: Value = retry.json().await.unwrap();
    assert_eq!(retry, stored, "the same answer, ids and all");
    // A later upload paired with it is not one of its own tasks.
    let later = upload(&app, id, ADMIN_TOKEN, &gif(5, 16), None).await;
    assert_eq!(later.status(), StatusCode::CREATED);
    let again: Value = upload(&app, id, ADMIN_TOKEN, &gif(8, 16), Some(&meta))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(again["task_ids"], stored["task_ids"]);

    // Another clip, or other steps, under the taken name: a conflict naming the segment.
    let other_steps = json!({"client_ref": "ep7", "observations": vec![vec![0.5f32; 2]; 8]});
    for (clip, meta) in [(gif(8, 32), &meta), (gif(8, 16), &other_steps)] {
        let (status, message) =
            refusal(upload(&app, id, ADMIN_TOKEN, &clip, Some(meta)).await).await;
        assert_eq!(status, StatusCode::CONFLICT);
        let segment = stored["segment_id"].as_i64().unwrap();
        assert!(message.contains(&format!("segment {segment}")), "{message}");
    }
    let segments = app
        .store()
        .sample_segments(clicker::domain::ExperimentId(id), 100)
        .await
        .unwrap();
    assert_eq!(segments.len(), 3, "retries stored nothing more");

    // A watch clip retried likewise; a pair segment's name is not a watch clip's.
    let watched = external_experiment(&app, "retries-watch", json!({"feedback": "both"})).await;
    let clip_meta = json!({"client_ref": "w1"});
    let first = watch_clip(&app, watched, &clip_meta).await;
    assert_eq!(first.status(), StatusCode::CREATED);
    let first: Value = first.json().await.unwrap();
    let retry = watch_clip(&app, watched, &clip_meta).await;
    assert_eq!(retry.status(), StatusCode::OK);
    assert_eq!(retry.json::<Value>().await.unwrap(), first);
    let pair_segment = json!({"client_ref": "p1"});
    let pair = app
        .upload_clip(
            watched,
            "segments",
            ADMIN_TOKEN,
            &gif(8, 16),
            Some(&pair_segment),
        )
        .await;
    assert_eq!(pair.status(), StatusCode::CREATED);
    let (status, _) = refusal(watch_clip(&app, watched, &pair_segment).await).await;
    assert_eq!(status, StatusCode::CONFLICT, "p1 is a pair segment");
    let (status, _) = refusal(
        app.upload_clip(
            watched,
            "segments",
            ADMIN_TOKEN,
            &gif(8, 16),
            Some(&clip_meta),
        )
        .await,
    )
    .await;
    assert_eq!(status, StatusCode::CONFLICT, "w1 is a watch clip");
}

async fn watch_clip(app: &TestApp, experiment: i64, meta: &Value) -> reqwest::Response {
    app.upload_clip(
        experiment,
        "watch-clips",
        ADMIN_TOKEN,
        &gif(8, 16),
        Some(meta),
    )
    .await
}

#[tokio::test]
async fn a_pair_is_queued_under_the_json_body_limit_not_the_uploads() {
    let app = TestApp::spawn().await;
    let id = external_experiment(&app, "limits", json!({"pairing": "client"})).await;
    // 100 KB of JSON: past the ordinary limit (64 KiB), far below the upload limit.
    let padding = "x".repeat(100_000);
    let response = app
        .post_json(
            &format!("/api/v1/experiments/{id}/pairs"),
            Some(ADMIN_TOKEN),
            &json!({"left_segment_id": 1, "right_segment_id": 2, "note": padding}),
        )
        .await;
    assert_eq!(response.status(), StatusCode::PAYLOAD_TOO_LARGE);
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["error"]["code"], "payload_too_large", "{body}");
}
