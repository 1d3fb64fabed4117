//! The REST API and pages over real HTTP: tasks, labels, roles and bad input.

mod common;

use common::{TestApp, ADMIN_TOKEN};
use reqwest::StatusCode;
use serde_json::{json, Value};

#[tokio::test]
async fn healthz_answers_ok() {
    let app = TestApp::spawn().await;
    let response = app.get("/healthz", None).await;
    assert_eq!(response.status(), StatusCode::OK);
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["status"], "ok");
}

#[tokio::test]
async fn healthz_fails_once_the_database_file_is_removed_while_served() {
    let app = TestApp::spawn().await;
    let db = app.app.state.config.data_dir.join("clicker.db");
    std::fs::rename(&db, db.with_extension("moved")).expect("moved away");
    let response = app.get("/healthz", None).await;
    assert_eq!(response.status(), StatusCode::SERVICE_UNAVAILABLE);
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["error"]["code"], "database_gone", "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .is_some_and(|m| m.contains("was removed")),
        "{body}"
    );
    // A write is refused, not acknowledged into the file that is gone (it is looked at
    // once a second), and reads go on.
    tokio::time::sleep(std::time::Duration::from_millis(1100)).await;
    let write = app
        .post_json(
            "/api/v1/trainers",
            Some(ADMIN_TOKEN),
            &json!({"display_name": "after"}),
        )
        .await;
    assert_eq!(write.status(), StatusCode::SERVICE_UNAVAILABLE);
    let body: Value = write.json().await.unwrap();
    assert_eq!(body["error"]["code"], "database_gone", "{body}");
}

#[tokio::test]
async fn a_fresh_database_has_the_default_cartpole_experiment() {
    let app = TestApp::spawn().await;
    let body: Value = app.get_json("/api/v1/experiments", None).await;
    let experiments = body["experiments"].as_array().unwrap();
    assert_eq!(experiments.len(), 1);
    let e = &experiments[0];
    assert_eq!(e["env"], "cartpole");
    for key in [
        "id",
        "labels",
        "reward_model_version",
        "policy_version",
        "env_steps",
    ] {
        assert!(e.get(key).is_some(), "missing {key} in {e}");
    }
    assert!(
        e.get("mean_true_return").is_none(),
        "true returns leak to the public: {e}"
    );
}

#[tokio::test]
async fn only_admins_see_true_returns_of_an_experiment() {
    let app = TestApp::spawn().await;
    let trainer = app.new_trainer("t").await;
    let as_trainer: Value = app.get_json("/api/v1/experiments/1", Some(&trainer)).await;
    assert!(as_trainer.get("mean_true_return").is_none());
    let as_admin: Value = app
        .get_json("/api/v1/experiments/1", Some(ADMIN_TOKEN))
        .await;
    assert!(as_admin.get("mean_true_return").is_some(), "{as_admin}");
}

#[tokio::test]
async fn next_task_is_204_when_nothing_is_queued() {
    let app = TestApp::spawn().await;
    let trainer = app.new_trainer("t").await;
    let response = app.get("/api/v1/tasks/next", Some(&trainer)).await;
    assert_eq!(response.status(), StatusCode::NO_CONTENT);
    // A client is told when to ask again: soon, or later while the experiment is paused.
    assert_eq!(response.headers()["retry-after"], "2");
    let paused = app
        .post_json("/api/v1/experiments/1/pause", Some(ADMIN_TOKEN), &json!({}))
        .await;
    assert!(paused.status().is_success());
    let response = app.get("/api/v1/tasks/next", Some(&trainer)).await;
    assert_eq!(response.status(), StatusCode::NO_CONTENT);
    assert_eq!(response.headers()["retry-after"], "5");
    assert!(response.headers().contains_key("x-clicker-waiting"));
}

#[tokio::test]
async fn a_trainer_labels_a_pair_and_the_label_is_stored() {
    let app = TestApp::spawn().await;
    let trainer = app.new_trainer("t").await;
    let task_id = app.seed_pair(10.0, 20.0).await;
    let task: Value = app.get_json("/api/v1/tasks/next", Some(&trainer)).await;
    assert_eq!(task["id"], task_id.0);
    assert_eq!(task["kind"], "pair");
    let clips = task["clips"].as_array().unwrap();
    assert_eq!(clips.len(), 2);
    assert!(clips[0]["url"].as_str().unwrap().starts_with("/clips/"));
    assert_eq!(clips[0]["frames"], 1);
    assert!(
        !task.to_string().contains("true_return"),
        "truth leaked: {task}"
    );

    let response = app
        .post_json(
            &format!("/api/v1/tasks/{}/label", task_id.0),
            Some(&trainer),
            &json!({"choice": "right", "response_ms": 2300}),
        )
        .await;
    assert_eq!(response.status(), StatusCode::CREATED);
    let labels = app
        .store()
        .labels_after(clicker::domain::ExperimentId(1), 0, 10)
        .await
        .unwrap();
    assert_eq!(labels.len(), 1);
    assert_eq!(labels[0].choice, clicker::domain::Choice::Right);
    assert_eq!(labels[0].response_ms, Some(2300));
    let experiment: Value = app.get_json("/api/v1/experiments/1", None).await;
    assert_eq!(experiment["labels"], 1);
}

#[tokio::test]
async fn a_trainer_cannot_label_the_same_pair_twice() {
    let app = TestApp::spawn().await;
    let trainer = app.new_trainer("t").await;
    let task = app.seed_pair(1.0, 2.0).await;
    let path = format!("/api/v1/tasks/{}/label", task.0);
    let first = app
        .post_json(&path, Some(&trainer), &json!({"choice": "left"}))
        .await;
    assert_eq!(first.status(), StatusCode::CREATED);
    let second = app
        .post_json(&path, Some(&trainer), &json!({"choice": "right"}))
        .await;
    assert_eq!(second.status(), StatusCode::CONFLICT);
    let body: Value = second.json().await.unwrap();
    assert_eq!(body["error"]["code"], "already_labelled");
}

#[tokio::test]
async fn a_retried_post_with_the_same_idempotency_key_returns_the_first_label() {
    let app = TestApp::spawn().await;
    let trainer = app.new_trainer("t").await;
    let task = app.seed_pair(1.0, 2.0).await;
    // A key is 1-128 visible characters: spaces and tabs are refused, nothing stored.
    for bad in ["a b", "a\tb", ""] {
        let refused = app
            .http
            .post(format!("{}/api/v1/tasks/{}/label", app.url, task.0))
            .bearer_auth(&trainer)
            .header("Idempotency-Key", bad)
            .json(&json!({"choice": "equal"}))
            .send()
            .await
            .unwrap();
        assert_eq!(refused.status(), StatusCode::BAD_REQUEST, "{bad:?}");
    }
    let post = || {
        app.http
            .post(format!("{}/api/v1/tasks/{}/label", app.url, task.0))
            .bearer_auth(&trainer)
            .header("Idempotency-Key", "abc-1")
            .json(&json!({"choice": "equal"}))
            .send()
    };
    let first = post().await.unwrap();
    assert_eq!(first.status(), StatusCode::CREATED);
    let first: Value = first.json().await.unwrap();
    let again = post().await.unwrap();
    assert_eq!(again.status(), StatusCode::OK);
    let again: Value = again.json().await.unwrap();
    assert_eq!(first["label_id"], again["label_id"]);
    let count = app
        .store()
        .count_labels(clicker::domain::ExperimentId(1))
        .await
        .unwrap();
    assert_eq!(count, 1);
}

#[tokio::test]
async fn a_retry_with_another_answer_is_refused_naming_the_stored_one_and_a_paused_trainer_gets_the_replay(
) {
    let app = TestApp::spawn().await;
    let trainer = app.new_trainer("t").await;
    let (task, other) = (app.seed_pair(1.0, 2.0).await, app.seed_pair(3.0, 4.0).await);
    let post = |task: clicker::domain::TaskId, key: &'static str, body: Value| {
        app.http
            .post(format!("{}/api/v1/tasks/{}/label", app.url, task.0))
            .bearer_auth(&trainer)
            .header("Idempotency-Key", key)
            .json(&body)
            .send()
    };
    let sent = json!({"choice": "left", "response_ms": 900, "paused_ms": 300});
    let first = post(task, "k-1", sent.clone()).await.unwrap();
    assert_eq!(first.status(), StatusCode::CREATED);
    for changed in [
        json!({"choice": "right", "response_ms": 900, "paused_ms": 300}),
        json!({"choice": "left", "paused_ms": 300}),
        json!({"choice": "left", "response_ms": 900}),
        json!({"choice": "left", "response_ms": 900, "paused_ms": 300, "slowest_speed": 0.5}),
    ] {
        let refused = post(task, "k-1", changed.clone()).await.unwrap();
        assert_eq!(
            refused.status(),
            StatusCode::UNPROCESSABLE_ENTITY,
            "{changed}"
        );
        let body: Value = refused.json().await.unwrap();
        let message = body["error"]["message"].as_str().unwrap();
        assert!(
            message.contains("\"left\"")
                && message.contains("response_ms 900")
                && message.contains("paused_ms 300")
                && message.contains("slowest_speed none"),
            "{message}"
        );
    }
    let labels = app
        .get_json("/api/v1/experiments/1/labels", Some(ADMIN_TOKEN))
        .await;
    assert_eq!(labels["labels"].as_array().unwrap().len(), 1);
    assert_eq!(labels["labels"][0]["choice"], "left");

    // Paused after answering (as a failed gold answer pauses): the retry of that answer is
    // still its replay, so the client learns it was stored; a new answer is refused.
    let me = app.get_json("/api/v1/me", Some(&trainer)).await;
    assert_eq!(me["status"], "active");
    let paused = app
        .post_json(
            &format!("/api/v1/trainers/{}/pause", me["id"]),
            Some(ADMIN_TOKEN),
            &json!({}),
        )
        .await;
    assert_eq!(paused.status(), StatusCode::OK);
    // The trainer can learn it without being refused first.
    let me = app.get_json("/api/v1/me", Some(&trainer)).await;
    assert_eq!(me["status"], "paused");
    let replay = post(task, "k-1", sent.clone()).await.unwrap();
    assert_eq!(replay.status(), StatusCode::OK);
    let replay: Value = replay.json().await.unwrap();
    assert_eq!(replay["choice"], "left");
    let new = post(other, "k-2", sent.clone()).await.unwrap();
    assert_eq!(new.status(), StatusCode::FORBIDDEN);
    let reused = post(other, "k-1", sent).await.unwrap();
    assert_eq!(reused.status(), StatusCode::FORBIDDEN, "another task's key");
}

#[tokio::test]
async fn an_idempotency_key_used_for_another_task_is_refused_not_replayed() {
    let app = TestApp::spawn().await;
    let trainer = app.new_trainer("t").await;
    let (first, second) = (app.seed_pair(1.0, 2.0).await, app.seed_pair(3.0, 4.0).await);
    let post = |task: clicker::domain::TaskId| {
        app.http
            .post(format!("{}/api/v1/tasks/{}/label", app.url, task.0))
            .bearer_auth(&trainer)
            .header("Idempotency-Key", "same-key")
            .json(&json!({"choice": "left"}))
            .send()
    };
    assert_eq!(post(first).await.unwrap().status(), StatusCode::CREATED);
    let reused = post(second).await.unwrap();
    assert_eq!(reused.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let body: Value = reused.json().await.unwrap();
    let message = body["error"]["message"].as_str().unwrap();
    assert!(message.contains(&format!("task {}", first.0)), "{message}");
    let count = app
        .store()
        .count_labels(clicker::domain::ExperimentId(1))
        .await
        .unwrap();
    assert_eq!(count, 1, "the second task got no label");
}

#[tokio::test]
async fn bad_label_bodies_get_clear_4xx_errors() {
    let app = TestApp::spawn().await;
    let trainer = app.new_trainer("t").await;
    let task = app.seed_pair(1.0, 2.0).await;
    let path = format!("/api/v1/tasks/{}/label", task.0);
    let cases = [
        (
            json!({"choice": "up"}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "choice",
        ),
        (json!({}), StatusCode::UNPROCESSABLE_ENTITY, "choice"),
        (
            json!({"choice": "left", "response_ms": -5}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "response_ms",
        ),
        (
            json!({"choice": "left", "colour": "red"}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "colour",
        ),
        (
            json!({"choice": 3}),
            StatusCode::UNPROCESSABLE_ENTITY,
            "choice",
        ),
    ];
    for (body, status, mentions) in cases {
        let response = app.post_json(&path, Some(&trainer), &body).await;
        assert_eq!(response.status(), status, "for {body}");
        let error: Value = response.json().await.unwrap();
        let message = error["error"]["message"].as_str().unwrap();
        assert!(
            message.contains(mentions),
            "{message:?} should mention {mentions}"
        );
    }
    const JSON: Option<&str> = Some("application/json");
    let malformed = app
        .post_raw(&path, &trainer, JSON, "{\"choice\": ".into())
        .await;
    assert_eq!(malformed.status(), StatusCode::BAD_REQUEST);
    let not_json = app
        .post_raw(&path, &trainer, None, "choice=left".into())
        .await;
    assert_eq!(not_json.status(), StatusCode::UNSUPPORTED_MEDIA_TYPE);
    // The body's fields in an array, which serde would read as the struct.
    let array = app
        .post_raw(&path, &trainer, JSON, "[\"left\"]".into())
        .await;
    assert_eq!(array.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let error: Value = array.json().await.unwrap();
    assert!(
        error["error"]["message"]
            .as_str()
            .unwrap()
            .contains("JSON object"),
        "{error}"
    );
    // A `+json` media type with parameters is JSON.
    let typed = app
        .post_raw(
            &path,
            &trainer,
            Some("application/vnd.api+json; charset=utf-8"),
            "{\"choice\": \"sideways\"}".into(),
        )
        .await;
    assert_eq!(typed.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let huge_body = format!("{{\"choice\": \"{}\"}}", "x".repeat(200_000));
    let huge = app.post_raw(&path, &trainer, JSON, huge_body).await;
    assert_eq!(huge.status(), StatusCode::PAYLOAD_TOO_LARGE);
    for (path, status) in [
        ("/api/v1/tasks/999/label", StatusCode::NOT_FOUND),
        ("/api/v1/tasks/abc/label", StatusCode::NOT_FOUND),
    ] {
        let response = app
            .post_json(path, Some(&trainer), &json!({"choice": "left"}))
            .await;
        assert_eq!(response.status(), status, "{path}");
    }
    assert_eq!(
        app.store()
            .count_labels(clicker::domain::ExperimentId(1))
            .await
            .unwrap(),
        0
    );
}

#[tokio::test]
async fn admin_routes_refuse_trainers_and_strangers() {
    let app = TestApp::spawn().await;
    let trainer = app.new_trainer("t").await;
    let task = app.seed_pair(1.0, 2.0).await;
    for path in [
        format!("/api/v1/tasks/{}/truth", task.0),
        "/api/v1/segments/1".to_string(),
    ] {
        assert_eq!(
            app.get(&path, None).await.status(),
            StatusCode::UNAUTHORIZED,
            "{path}"
        );
        assert_eq!(
            app.get(&path, Some("not-a-token")).await.status(),
            StatusCode::UNAUTHORIZED,
            "{path}"
        );
        assert_eq!(
            app.get(&path, Some(&trainer)).await.status(),
            StatusCode::FORBIDDEN,
            "{path}"
        );
        assert_eq!(
            app.get(&path, Some(ADMIN_TOKEN)).await.status(),
            StatusCode::OK,
            "{path}"
        );
    }
    let create = app
        .post_json(
            "/api/v1/trainers",
            Some(&trainer),
            &json!({"display_name": "x"}),
        )
        .await;
    assert_eq!(create.status(), StatusCode::FORBIDDEN);
    let truth: Value = app
        .get_json(
            &format!("/api/v1/tasks/{}/truth", task.0),
            Some(ADMIN_TOKEN),
        )
        .await;
    assert_eq!(truth["left_return"], 1.0);
    assert_eq!(truth["right_return"], 2.0);
}

#[tokio::test]
async fn a_leased_task_is_skipped_by_other_trainers_until_labelled() {
    let app = TestApp::spawn().await;
    let (a, b) = (app.new_trainer("a").await, app.new_trainer("b").await);
    let task = app.seed_pair(1.0, 2.0).await;
    let got: Value = app.get_json("/api/v1/tasks/next", Some(&a)).await;
    assert_eq!(got["id"], task.0);
    assert_eq!(
        app.get("/api/v1/tasks/next", Some(&b)).await.status(),
        StatusCode::NO_CONTENT
    );
    // The holder asking again gets the same task back (a reload loses nothing).
    let again: Value = app.get_json("/api/v1/tasks/next", Some(&a)).await;
    assert_eq!(again["id"], task.0);
    // Preloading: excluding the shown task leaves nothing else.
    let excluded = app
        .get(&format!("/api/v1/tasks/next?exclude={}", task.0), Some(&a))
        .await;
    assert_eq!(excluded.status(), StatusCode::NO_CONTENT);
    let bad = app.get("/api/v1/tasks/next?exclude=x", Some(&a)).await;
    assert_eq!(bad.status(), StatusCode::BAD_REQUEST);
}

#[tokio::test]
async fn the_label_page_gives_a_new_visitor_an_httponly_samesite_session() {
    let app = TestApp::spawn().await;
    let response = app.get("/label", None).await;
    assert_eq!(response.status(), StatusCode::OK);
    let cookie = response
        .headers()
        .get("set-cookie")
        .expect("a session cookie")
        .to_str()
        .unwrap()
        .to_string();
    assert!(cookie.starts_with("clicker_session="), "{cookie}");
    assert!(
        cookie.contains("HttpOnly") && cookie.contains("SameSite=Lax"),
        "{cookie}"
    );
    assert!(
        !cookie.contains("Secure"),
        "plain HTTP would drop it: {cookie}"
    );
    // Behind a TLS-terminating proxy the cookie never travels over plain HTTP.
    let behind_tls = app
        .http
        .get(format!("{}/label", app.url))
        .header("x-forwarded-proto", "https")
        .send()
        .await
        .unwrap();
    let secure = behind_tls.headers()["set-cookie"].to_str().unwrap();
    assert!(secure.ends_with("; Secure"), "{secure}");
    let session = cookie.split(';').next().unwrap().to_string();
    let task = app.seed_pair(1.0, 2.0).await;
    let with_cookie = |origin: Option<&str>| {
        let mut req = app
            .http
            .post(format!("{}/api/v1/tasks/{}/label", app.url, task.0))
            .header("cookie", &session)
            .json(&json!({"choice": "left"}));
        if let Some(o) = origin {
            req = req.header("origin", o);
        }
        req.send()
    };
    let forged = with_cookie(Some("http://evil.example")).await.unwrap();
    assert_eq!(forged.status(), StatusCode::FORBIDDEN);
    let own = with_cookie(Some(&app.url)).await.unwrap();
    assert_eq!(own.status(), StatusCode::CREATED);
}

#[tokio::test]
async fn clips_are_immutable_with_etags() {
    let app = TestApp::spawn().await;
    let trainer = app.new_trainer("t").await;
    app.seed_pair(1.0, 2.0).await;
    let task: Value = app.get_json("/api/v1/tasks/next", Some(&trainer)).await;
    let url = task["clips"][0]["url"].as_str().unwrap();
    let response = app.get(url, None).await;
    assert_eq!(response.status(), StatusCode::OK);
    let headers = response.headers().clone();
    assert!(headers["cache-control"]
        .to_str()
        .unwrap()
        .contains("immutable"));
    let etag = headers["etag"].to_str().unwrap().to_string();
    let cached = app
        .http
        .get(format!("{}{url}", app.url))
        .header("if-none-match", etag)
        .send()
        .await
        .unwrap();
    assert_eq!(cached.status(), StatusCode::NOT_MODIFIED);
    // Dot segments sent as they are (reqwest would resolve plain ones before sending) and
    // percent-encoded: the clip route's own 404, not a file outside the clip directory.
    for path in [
        "/clips/..%2F..%2Fetc%2Fpasswd",
        "/clips/%2e%2e%2f%2e%2e%2fetc%2fpasswd",
        "/clips/..%2Fclicker.db",
    ] {
        let response = app.get(path, None).await;
        assert_eq!(response.status(), StatusCode::NOT_FOUND, "{path}");
        let body: Value = response.json().await.unwrap();
        assert_eq!(body["error"]["code"], "not_found", "{path}: {body}");
    }
    assert_eq!(
        app.get("/clips/zzzz.png", None).await.status(),
        StatusCode::NOT_FOUND
    );
}

#[tokio::test]
async fn a_filmstrip_gone_from_disk_is_drawn_again_byte_for_byte() {
    let app = TestApp::spawn().await;
    let trainer = app.new_trainer("t").await;
    app.seed_rendered_pair(0.2).await;
    let task: Value = app.get_json("/api/v1/tasks/next", Some(&trainer)).await;
    let mut originals = Vec::new();
    for clip in task["clips"].as_array().unwrap() {
        let url = clip["url"].as_str().unwrap().to_string();
        let key = url
            .trim_start_matches("/clips/")
            .trim_end_matches(".png")
            .to_string();
        let response = app.get(&url, None).await;
        assert_eq!(response.status(), StatusCode::OK);
        originals.push((url, key, response.bytes().await.unwrap()));
    }
    // One file deleted, the other left empty: what a power cut can do to a file written
    // without an fsync, or a restore of the database without the clips directory.
    for (i, (_, key, _)) in originals.iter().enumerate() {
        let path = app.app.state.clips.path(key, "png").unwrap();
        if i == 0 {
            std::fs::remove_file(&path).unwrap();
        } else {
            std::fs::write(&path, b"").unwrap();
        }
        assert!(!app.app.state.clips.exists(key, "png"));
    }
    for (url, _, bytes) in &originals {
        let response = app.get(url, None).await;
        assert_eq!(response.status(), StatusCode::OK, "{url}");
        assert_eq!(
            response.headers()["content-type"].to_str().unwrap(),
            "image/png"
        );
        assert_eq!(
            &response.bytes().await.unwrap(),
            bytes,
            "{url} drawn differently"
        );
    }
    // Cached again on disk.
    for (_, key, _) in &originals {
        assert!(app.app.state.clips.exists(key, "png"));
    }
    // A key no segment has stays a 404.
    assert_eq!(
        app.get("/clips/0123456789abcdef0123456789abcdef.png", None)
            .await
            .status(),
        StatusCode::NOT_FOUND
    );
}

/// One raw HTTP/1.1 exchange; the response head, lower-cased.
async fn raw_head(app: &TestApp, request: String) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut stream = tokio::net::TcpStream::connect(app.app.addr)
        .await
        .expect("connects");
    stream.write_all(request.as_bytes()).await.expect("sent");
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    while !got.windows(4).any(|w| w == b"\r\n\r\n") {
        let n = stream.read(&mut buf).await.expect("reads");
        assert!(n > 0, "closed before a response");
        got.extend_from_slice(&buf[..n]);
    }
    let end = got.windows(4).position(|w| w == b"\r\n\r\n").unwrap_or(0);
    String::from_utf8_lossy(&got[..end]).to_lowercase()
}

#[tokio::test]
async fn a_refused_request_with_a_body_says_the_connection_closes_so_pooled_clients_reconnect() {
    let app = TestApp::spawn().await;
    let body = r#"{"left_segment_id":1,"right_segment_id":2}"#;
    let refused = raw_head(
        &app,
        format!(
            "POST /api/v1/experiments/1/pairs HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer \
             not-a-token\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
            body.len()
        ),
    )
    .await;
    assert!(refused.starts_with("http/1.1 401"), "{refused}");
    assert!(refused.contains("connection: close"), "{refused}");
    // A refusal without a body, and a request that succeeds, keep the connection.
    let plain = raw_head(
        &app,
        "GET /api/v1/me HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer not-a-token\r\n\r\n".into(),
    )
    .await;
    assert!(plain.starts_with("http/1.1 401"), "{plain}");
    assert!(!plain.contains("connection: close"), "{plain}");
    let trainer = app.new_trainer("t").await;
    let task = app.seed_pair(1.0, 2.0).await;
    let label = r#"{"choice":"left"}"#;
    let stored = raw_head(
        &app,
        format!(
            "POST /api/v1/tasks/{}/label HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {trainer}\r\n\
             Content-Type: application/json\r\nContent-Length: {}\r\n\r\n{label}",
            task.0,
            label.len()
        ),
    )
    .await;
    assert!(stored.starts_with("http/1.1 201"), "{stored}");
    assert!(!stored.contains("connection: close"), "{stored}");
}

#[tokio::test]
async fn a_label_says_how_long_its_pair_was_held_by_the_servers_clock_whatever_the_page_reports() {
    let app = TestApp::spawn().await;
    let trainer = app.new_trainer("t").await;
    let (held, unleased) = (app.seed_pair(1.0, 2.0).await, app.seed_pair(3.0, 4.0).await);
    let handed: Value = app.get_json("/api/v1/tasks/next", Some(&trainer)).await;
    assert_eq!(handed["id"], held.0);
    tokio::time::sleep(std::time::Duration::from_millis(400)).await;
    // Handed again (a reload): the pair's time runs from its first hand-out.
    let again: Value = app.get_json("/api/v1/tasks/next", Some(&trainer)).await;
    assert_eq!(again["id"], held.0);
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    // The page claims a long look; the server measured what it measured.
    let post = |task: clicker::domain::TaskId| {
        app.http
            .post(format!("{}/api/v1/tasks/{}/label", app.url, task.0))
            .bearer_auth(&trainer)
            .json(&json!({"choice": "left", "response_ms": 60000}))
            .send()
    };
    assert_eq!(post(held).await.unwrap().status(), StatusCode::CREATED);
    // A task named by id without being handed out has no hand-out to measure from.
    assert_eq!(post(unleased).await.unwrap().status(), StatusCode::CREATED);
    let labels = app
        .get_json("/api/v1/experiments/1/labels", Some(ADMIN_TOKEN))
        .await;
    let labels = labels["labels"].as_array().unwrap();
    let ms = labels[0]["held_ms"]
        .as_i64()
        .expect("held_ms of a leased pair");
    assert!((700..30_000).contains(&ms), "held {ms} ms");
    assert_eq!(labels[0]["response_ms"], 60000);
    assert!(labels[1]["held_ms"].is_null(), "{}", labels[1]);

    // The label page fetches the next pair while one is shown: that pair's time runs from
    // the answer before it, not from its hand-out.
    let (shown, prefetched) = (app.seed_pair(5.0, 6.0).await, app.seed_pair(7.0, 8.0).await);
    let first: Value = app.get_json("/api/v1/tasks/next", Some(&trainer)).await;
    assert_eq!(first["id"], shown.0);
    let path = format!("/api/v1/tasks/next?exclude={}", shown.0);
    let next: Value = app.get_json(&path, Some(&trainer)).await;
    assert_eq!(next["id"], prefetched.0);
    tokio::time::sleep(std::time::Duration::from_millis(600)).await;
    assert_eq!(post(shown).await.unwrap().status(), StatusCode::CREATED);
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    assert_eq!(
        post(prefetched).await.unwrap().status(),
        StatusCode::CREATED
    );
    let labels = app
        .get_json("/api/v1/experiments/1/labels", Some(ADMIN_TOKEN))
        .await;
    let held = |i: usize| labels["labels"][i]["held_ms"].as_i64().expect("held_ms");
    assert!(held(2) >= 600, "the shown pair: {}", held(2));
    assert!(
        (200..600).contains(&held(3)),
        "the prefetched pair counts from the answer before it: {}",
        held(3)
    );
    // The trainers' table gives each one's median of it beside their own reports'.
    let trainers = app
        .get_json("/api/v1/experiments/1/trainers", Some(ADMIN_TOKEN))
        .await;
    let row = &trainers["trainers"][0];
    let mut mine = [ms, held(2), held(3)];
    mine.sort_unstable();
    assert_eq!(row["median_held_ms"], mine[1], "{row}");
    assert_eq!(row["median_response_ms"], 60000);
}

#[tokio::test]
async fn the_pages_scripts_and_styles_come_gzipped_and_an_unchanged_copy_is_a_304() {
    use std::io::Read;
    let app = TestApp::spawn().await;
    for path in [
        "/static/label.js",
        "/static/watch.js",
        "/static/player.js",
        "/static/style.css",
        "/static/admin.js",
        "/static/admin.css",
    ] {
        let url = format!("{}{path}", app.url);
        let plain = app.http.get(&url).send().await.unwrap();
        assert_eq!(plain.status(), StatusCode::OK, "{path}");
        assert!(plain.headers().get("content-encoding").is_none(), "{path}");
        let etag = plain.headers()["etag"].to_str().unwrap().to_string();
        let text = plain.text().await.unwrap();
        let gzipped = app
            .http
            .get(&url)
            .header("accept-encoding", "gzip, deflate, br")
            .send()
            .await
            .unwrap();
        assert_eq!(gzipped.headers()["content-encoding"], "gzip", "{path}");
        let gzip_etag = gzipped.headers()["etag"].to_str().unwrap().to_string();
        assert_ne!(gzip_etag, etag, "{path}: one strong tag per representation");
        assert_eq!(gzipped.headers()["vary"], "accept-encoding");
        let bytes = gzipped.bytes().await.unwrap();
        assert!(
            bytes.len() * 2 < text.len(),
            "{path}: {} of {}",
            bytes.len(),
            text.len()
        );
        let mut unzipped = String::new();
        flate2::read::GzDecoder::new(&bytes[..])
            .read_to_string(&mut unzipped)
            .unwrap();
        assert_eq!(unzipped, text, "{path}");
        let again = app
            .http
            .get(&url)
            .header("if-none-match", etag.clone())
            .send()
            .await
            .unwrap();
        assert_eq!(again.status(), StatusCode::NOT_MODIFIED, "{path}");
        assert_eq!(again.headers()["etag"], etag.as_str());
        assert!(again.bytes().await.unwrap().is_empty());
        let stale = app
            .http
            .get(&url)
            .header("if-none-match", "\"an-older-build\"")
            .send()
            .await
            .unwrap();
        assert_eq!(stale.status(), StatusCode::OK, "{path}");
    }
}
