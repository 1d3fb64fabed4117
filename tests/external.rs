//! Clients that bring their own environment, over real HTTP: segment uploads (GIF, PNG filmstrips, WebM/MP4), validation and bounds, pairs queued uniformly or by the client's priority, labels pulled back.

mod common;

use common::{TestApp, ADMIN_TOKEN};
use image::codecs::gif::GifEncoder;
use image::{Delay, Frame, Rgba, RgbaImage};
use reqwest::StatusCode;
use serde_json::{json, Value};

/// An animated GIF of `frames` frames, `side` pixels square, with a moving bar.
fn gif(frames: u32, side: u32) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut encoder = GifEncoder::new(&mut out);
        let frames = (0..frames).map(|i| {
            let mut image = RgbaImage::from_pixel(side, side, Rgba([250, 250, 250, 255]));
            for y in 0..side {
                image.put_pixel((i * 3) % side, y, Rgba([20, 60, 200, 255]));
            }
            Frame::from_parts(image, 0, 0, Delay::from_numer_denom_ms(40, 1))
        });
        encoder.encode_frames(frames).expect("gif encodes");
    }
    out
}

/// A PNG filmstrip of `columns` × `rows` tiles of `w` × `h`.
fn filmstrip(columns: u32, rows: u32, w: u32, h: u32) -> Vec<u8> {
    let strip = RgbaImage::from_pixel(columns * w, rows * h, Rgba([10, 200, 10, 255]));
    let mut png = Vec::new();
    strip
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .expect("png encodes");
    png
}

/// A multipart/form-data body with a `clip` file part and an optional `meta` JSON part.
fn multipart(clip: &[u8], meta: Option<&Value>) -> (String, Vec<u8>) {
    let boundary = "clicker-test-boundary-7MA4YWxkTrZu0gW";
    let mut body = Vec::new();
    body.extend_from_slice(
        format!(
            "--{boundary}\r\nContent-Disposition: form-data; name=\"clip\"; filename=\"clip\"\r\n\
             Content-Type: application/octet-stream\r\n\r\n"
        )
        .as_bytes(),
    );
    body.extend_from_slice(clip);
    body.extend_from_slice(b"\r\n");
    if let Some(meta) = meta {
        body.extend_from_slice(
            format!(
                "--{boundary}\r\nContent-Disposition: form-data; name=\"meta\"\r\n\
                 Content-Type: application/json\r\n\r\n{meta}\r\n"
            )
            .as_bytes(),
        );
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    (format!("multipart/form-data; boundary={boundary}"), body)
}

async fn upload(
    app: &TestApp,
    experiment: i64,
    token: &str,
    clip: &[u8],
    meta: Option<&Value>,
) -> reqwest::Response {
    let (content_type, body) = multipart(clip, meta);
    app.http
        .post(format!(
            "{}/api/v1/experiments/{experiment}/segments",
            app.url
        ))
        .bearer_auth(token)
        .header("content-type", content_type)
        .body(body)
        .send()
        .await
        .expect("request")
}

async fn external_experiment(app: &TestApp, name: &str, config: Value) -> i64 {
    let response = app
        .post_json(
            "/api/v1/experiments",
            Some(ADMIN_TOKEN),
            &json!({"name": name, "env": "external", "config": config}),
        )
        .await;
    assert_eq!(response.status(), StatusCode::CREATED);
    let body: Value = response.json().await.unwrap();
    body["id"].as_i64().expect("experiment id")
}

#[tokio::test]
async fn uploaded_gifs_are_paired_uniformly_labelled_by_trainers_and_pulled_back() {
    let app = TestApp::spawn().await;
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
        .get(
            &format!("/api/v1/tasks/next?experiment={id}"),
            Some(&trainer),
        )
        .await
        .json()
        .await
        .unwrap();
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
        .get(
            &format!("/api/v1/experiments/{id}/labels"),
            Some(ADMIN_TOKEN),
        )
        .await
        .json()
        .await
        .unwrap();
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
    assert!(
        !app.app
            .state
            .workers
            .is_running(clicker::domain::ExperimentId(id)),
        "no simulation runs for an external experiment"
    );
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
        .get(
            &format!("/api/v1/tasks/next?experiment={id}"),
            Some(&trainer),
        )
        .await
        .json()
        .await
        .unwrap();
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
        .get(&format!("/api/v1/experiments/{id}"), Some(ADMIN_TOKEN))
        .await
        .json()
        .await
        .unwrap();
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
    }
    let trainer = app.new_trainer("t").await;
    let task: Value = app
        .get(
            &format!("/api/v1/tasks/next?experiment={id}"),
            Some(&trainer),
        )
        .await
        .json()
        .await
        .unwrap();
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
