//! A real browser on the trainer pages: headless Chromium driven over WebDriver labels with arrow keys, plays uploaded WebM clips frame by frame, and joins a study by a Prolific link through to its completion code.

mod common;

use common::TestApp;
use serde_json::{json, Value};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Chromium and ChromeDriver from Debian's packages (installed by `.ci/run`).
const CHROMIUM: &str = "/usr/bin/chromium";
const CHROMEDRIVER: &str = "/usr/bin/chromedriver";

struct Driver {
    child: Child,
    base: String,
    session: String,
    http: reqwest::Client,
    _profile: tempfile::TempDir,
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Driver {
    /// Starts ChromeDriver and a headless Chromium session, or `None` where they are not installed.
    async fn start() -> Option<Driver> {
        if !std::path::Path::new(CHROMEDRIVER).exists() || !std::path::Path::new(CHROMIUM).exists()
        {
            assert!(
                std::env::var_os("CI").is_none(),
                "CI must install chromium and chromium-driver (.ci/run does)"
            );
            eprintln!("skipping: {CHROMEDRIVER} or {CHROMIUM} is not installed");
            return None;
        }
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let child = Command::new(CHROMEDRIVER)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("chromedriver starts");
        let http = reqwest::Client::new();
        let base = format!("http://127.0.0.1:{port}");
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            let ready = http.get(format!("{base}/status")).send().await;
            if let Ok(r) = ready {
                let status: Value = r.json().await.unwrap_or_default();
                if status["value"]["ready"] == true {
                    break;
                }
            }
            assert!(
                Instant::now() < deadline,
                "chromedriver did not become ready"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let profile = tempfile::tempdir().expect("profile dir");
        let capabilities = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": {
                "binary": CHROMIUM,
                "args": [
                    "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                    "--disable-quic", "--no-first-run", "--disable-background-networking",
                    "--disable-component-update", "--disable-sync", "--window-size=1000,800",
                    format!("--user-data-dir={}", profile.path().display()),
                ]
            }
        }}});
        let created: Value = http
            .post(format!("{base}/session"))
            .json(&capabilities)
            .send()
            .await
            .expect("new session")
            .json()
            .await
            .expect("session json");
        let session = created["value"]["sessionId"]
            .as_str()
            .unwrap_or_else(|| panic!("no session: {created}"))
            .to_string();
        Some(Driver {
            child,
            base,
            session,
            http,
            _profile: profile,
        })
    }

    async fn command(&self, path: &str, body: Value) -> Value {
        let url = format!("{}/session/{}{path}", self.base, self.session);
        let response: Value = self
            .http
            .post(url)
            .json(&body)
            .send()
            .await
            .expect("webdriver command")
            .json()
            .await
            .expect("webdriver json");
        response["value"].clone()
    }

    async fn goto(&self, url: &str) {
        self.command("/url", json!({"url": url})).await;
    }

    async fn eval(&self, script: &str) -> Value {
        self.command("/execute/sync", json!({"script": script, "args": []}))
            .await
    }

    async fn press(&self, key: &str) {
        self.command(
            "/actions",
            json!({"actions": [{"type": "key", "id": "keyboard", "actions": [
                {"type": "keyDown", "value": key}, {"type": "keyUp", "value": key}
            ]}]}),
        )
        .await;
    }

    /// Waits until the page shows a task other than `previous`, ready for input.
    async fn wait_ready(&self, previous: Option<&str>) -> String {
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            let state = self
                .eval(
                    "const c = document.querySelector('[data-task-id]');\
                     return [document.body.dataset.state || '', c ? c.dataset.taskId : ''];",
                )
                .await;
            let (page_state, task) = (
                state[0].as_str().unwrap_or(""),
                state[1].as_str().unwrap_or(""),
            );
            if page_state == "ready" && !task.is_empty() && Some(task) != previous {
                return task.to_string();
            }
            assert!(
                Instant::now() < deadline,
                "page never became ready with a new task (state {page_state:?}, task {task:?})"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
}

const ARROW_LEFT: &str = "\u{E012}";
const ARROW_UP: &str = "\u{E013}";
const ARROW_RIGHT: &str = "\u{E014}";

#[tokio::test]
async fn arrow_keys_on_the_label_page_store_labels() {
    let app = TestApp::spawn().await;
    for i in 0..3 {
        app.seed_rendered_pair(i as f32 * 0.1).await;
    }
    let Some(driver) = Driver::start().await else {
        return;
    };
    driver.goto(&format!("{}/label", app.url)).await;
    let mut shown = driver.wait_ready(None).await;
    let mut expected = Vec::new();
    for (key, choice) in [
        (ARROW_LEFT, "left"),
        (ARROW_RIGHT, "right"),
        (ARROW_UP, "equal"),
    ] {
        driver.press(key).await;
        expected.push((shown.clone(), choice));
        let deadline = Instant::now() + Duration::from_secs(10);
        while (app
            .store()
            .count_labels(clicker::domain::ExperimentId(1))
            .await
            .unwrap() as usize)
            < expected.len()
        {
            assert!(
                Instant::now() < deadline,
                "the label for {choice} was not stored"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        if expected.len() < 3 {
            shown = driver.wait_ready(Some(&shown)).await;
        }
    }
    let labels = app
        .store()
        .labels_after(clicker::domain::ExperimentId(1), 0, 10)
        .await
        .unwrap();
    let stored: Vec<(String, &str)> = labels
        .iter()
        .map(|l| (l.task_id.0.to_string(), l.choice.as_str()))
        .collect();
    let expected: Vec<(String, &str)> = expected.into_iter().collect();
    assert_eq!(stored, expected);
    assert!(labels
        .iter()
        .all(|l| l.response_ms.is_some_and(|ms| ms >= 0)));
}

#[tokio::test]
async fn a_prolific_participant_joins_reads_the_instructions_labels_to_the_quota_and_gets_the_code()
{
    use clicker::config::ExperimentConfig;
    use clicker::http::{CreateExperiment, CreateInvite};
    let app = TestApp::spawn().await;
    let experiment = app
        .app
        .state
        .create_experiment(&CreateExperiment {
            name: "prolific study".into(),
            env: "cartpole".into(),
            config: ExperimentConfig {
                quota: Some(2),
                completion_code: Some("CLICK2DONE".into()),
                instructions: "Pick the clip where the **pole stays up** longer.".into(),
                ..Default::default()
            },
        })
        .await
        .expect("experiment");
    for i in 0..3 {
        app.seed_rendered_pair_in(experiment.id, i as f32 * 0.1)
            .await;
    }
    let invite = app
        .app
        .state
        .create_invite(experiment.id, &CreateInvite::default())
        .await
        .expect("invite");
    let Some(driver) = Driver::start().await else {
        return;
    };
    driver
        .goto(&format!(
            "{}{}?PROLIFIC_PID=60a1b2c3d4e5f60718293a4b&STUDY_ID=s1&SESSION_ID=x9",
            app.url,
            invite.join_path()
        ))
        .await;
    let text = driver
        .eval("return document.getElementById('instructions').innerHTML;")
        .await;
    assert!(
        text.as_str()
            .unwrap_or("")
            .contains("<strong>pole stays up</strong>"),
        "instructions come first: {text}"
    );
    driver
        .eval("document.getElementById('start').click(); return null;")
        .await;
    let first = driver.wait_ready(None).await;
    driver.press(ARROW_LEFT).await;
    driver.wait_ready(Some(&first)).await;
    driver.press(ARROW_RIGHT).await;
    let deadline = Instant::now() + Duration::from_secs(20);
    let code = loop {
        let code = driver
            .eval(
                "const c = document.getElementById('completion-code'); \
                 return c ? c.textContent.trim() : '';",
            )
            .await;
        if code.as_str().is_some_and(|c| !c.is_empty()) {
            break code;
        }
        assert!(
            Instant::now() < deadline,
            "the completion page never showed a code"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(code, "CLICK2DONE");
    let back = driver
        .eval("const a = document.getElementById('return'); return a ? a.href : '';")
        .await;
    assert_eq!(
        back,
        "https://app.prolific.com/submissions/complete?cc=CLICK2DONE"
    );
    let stats = app.store().trainer_stats(experiment.id).await.unwrap();
    assert_eq!(stats.len(), 1);
    assert_eq!(stats[0].labels, 2);
    assert_eq!(
        stats[0].external_id.as_deref(),
        Some("60a1b2c3d4e5f60718293a4b")
    );
    assert!(stats[0].completed_at.is_some());
}

#[tokio::test]
async fn uploaded_webm_clips_play_frame_by_frame_and_take_a_label() {
    let app = TestApp::spawn().await;
    let created: Value = app
        .post_json(
            "/api/v1/experiments",
            Some(common::ADMIN_TOKEN),
            &json!({"name": "videos", "env": "external"}),
        )
        .await
        .json()
        .await
        .unwrap();
    let id = created["id"].as_i64().unwrap();
    let webm = include_bytes!("fixtures/bars.webm");
    for _ in 0..2 {
        let boundary = "b0undary";
        let mut body = format!(
            "--{boundary}\r\nContent-Disposition: form-data; name=\"clip\"; filename=\"c.webm\"\r\n\r\n"
        )
        .into_bytes();
        body.extend_from_slice(webm);
        body.extend_from_slice(
            format!(
                "\r\n--{boundary}\r\nContent-Disposition: form-data; name=\"meta\"\r\n\r\n\
                 {{\"frames\":10,\"fps\":10,\"width\":64,\"height\":48}}\r\n--{boundary}--\r\n"
            )
            .as_bytes(),
        );
        let response = app
            .http
            .post(format!("{}/api/v1/experiments/{id}/segments", app.url))
            .bearer_auth(common::ADMIN_TOKEN)
            .header(
                "content-type",
                format!("multipart/form-data; boundary={boundary}"),
            )
            .body(body)
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), reqwest::StatusCode::CREATED);
    }
    let Some(driver) = Driver::start().await else {
        return;
    };
    driver
        .goto(&format!("{}/label?experiment={id}", app.url))
        .await;
    driver.wait_ready(None).await;
    // The clock moves through the video's frames, and what is drawn is the video (ffmpeg's
    // test pattern: bright, coloured), not a blank canvas.
    let deadline = Instant::now() + Duration::from_secs(15);
    let mut frames_seen = std::collections::HashSet::new();
    loop {
        let probe = driver
            .eval(
                "const c = document.getElementById('clip-left'); \
                 const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; \
                 let lit = 0; for (let i = 0; i < d.length; i += 4) { if (d[i] + d[i+1] + d[i+2] > 150) lit++; } \
                 return [document.getElementById('label-app').dataset.frame, lit, c.width];",
            )
            .await;
        let frame = probe[0].as_str().unwrap_or("").to_string();
        let lit = probe[1].as_u64().unwrap_or(0);
        assert_eq!(probe[2], 64, "the canvas takes the video's size");
        if lit > 500 {
            frames_seen.insert(frame);
        }
        if frames_seen.len() >= 3 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the video never played: frames drawn {frames_seen:?}, lit pixels {lit}"
        );
        tokio::time::sleep(Duration::from_millis(60)).await;
    }
    driver.press(ARROW_LEFT).await;
    let deadline = Instant::now() + Duration::from_secs(10);
    while app
        .store()
        .count_labels(clicker::domain::ExperimentId(id))
        .await
        .unwrap()
        < 1
    {
        assert!(Instant::now() < deadline, "the label was not stored");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
