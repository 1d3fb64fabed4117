//! TestApp: the real server on a random port with a fresh database, and typed helpers to drive it.
#![allow(dead_code)]

use clicker::config::{Config, ExperimentConfig, FeedbackMode, Secret};
use clicker::domain::{ExperimentId, SegmentId, TaskId, WatchClipId};
use clicker::store::{NewSegment, NewWatchClip};
use clicker::App;
use reqwest::StatusCode;
use serde_json::{json, Value};

pub const ADMIN_TOKEN: &str = "test-admin-token-0123456789";

pub struct TestApp {
    pub app: App,
    pub url: String,
    pub http: reqwest::Client,
    _dir: tempfile::TempDir,
}

impl TestApp {
    /// A server without workers, so tests decide what is queued.
    pub async fn spawn() -> TestApp {
        TestApp::spawn_with(|_| {}).await
    }

    pub async fn spawn_with(adjust: impl FnOnce(&mut Config)) -> TestApp {
        let dir = tempfile::tempdir().expect("temp dir");
        let mut config = Config {
            bind: "127.0.0.1:0".parse().expect("addr"),
            data_dir: dir.path().to_path_buf(),
            admin_token: Some(Secret::new(ADMIN_TOKEN)),
            start_workers: false,
            default_experiment: ExperimentConfig::default(),
            ..Config::default()
        };
        adjust(&mut config);
        let app = App::start(config).await.expect("app starts");
        let url = app.url();
        TestApp {
            app,
            url,
            http: reqwest::Client::new(),
            _dir: dir,
        }
    }

    pub fn store(&self) -> &clicker::store::Store {
        &self.app.state.store
    }

    pub async fn get(&self, path: &str, token: Option<&str>) -> reqwest::Response {
        let mut req = self.http.get(format!("{}{path}", self.url));
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        req.send().await.expect("request")
    }

    /// GET and the JSON body, whatever the status (check it with [`TestApp::get`] first
    /// where it matters).
    pub async fn get_json(&self, path: &str, token: Option<&str>) -> Value {
        self.get(path, token)
            .await
            .json()
            .await
            .expect("a JSON body")
    }

    pub async fn post_json(
        &self,
        path: &str,
        token: Option<&str>,
        body: &Value,
    ) -> reqwest::Response {
        let mut req = self.http.post(format!("{}{path}", self.url)).json(body);
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        req.send().await.expect("request")
    }

    /// PATCHes `body` to `path` as the admin.
    pub async fn patch_json(&self, path: &str, body: &Value) -> reqwest::Response {
        self.http
            .patch(format!("{}{path}", self.url))
            .bearer_auth(ADMIN_TOKEN)
            .json(body)
            .send()
            .await
            .expect("request")
    }

    /// POSTs a raw body with an optional Content-Type, for malformed-input tests.
    pub async fn post_raw(
        &self,
        path: &str,
        token: &str,
        content_type: Option<&str>,
        body: String,
    ) -> reqwest::Response {
        let mut req = self
            .http
            .post(format!("{}{path}", self.url))
            .bearer_auth(token)
            .body(body);
        if let Some(ct) = content_type {
            req = req.header("content-type", ct);
        }
        req.send().await.expect("request")
    }

    /// A new trainer made through the admin API; returns its bearer token.
    pub async fn new_trainer(&self, name: &str) -> String {
        let response = self
            .post_json(
                "/api/v1/trainers",
                Some(ADMIN_TOKEN),
                &json!({"display_name": name}),
            )
            .await;
        assert_eq!(response.status(), StatusCode::CREATED);
        let body: Value = response.json().await.expect("json");
        body["token"].as_str().expect("token").to_string()
    }

    /// An experiment with env `external` (a client brings the environment) made through
    /// the admin API; returns its id.
    pub async fn external_experiment(&self, name: &str, config: Value) -> i64 {
        let response = self
            .post_json(
                "/api/v1/experiments",
                Some(ADMIN_TOKEN),
                &json!({"name": name, "env": "external", "config": config}),
            )
            .await;
        assert_eq!(response.status(), StatusCode::CREATED);
        let body: Value = response.json().await.expect("json");
        body["id"].as_i64().expect("experiment id")
    }

    /// A new client token of `experiment` made through the admin API; returns the token.
    pub async fn client_token(&self, experiment: i64, note: &str) -> String {
        let response = self
            .post_json(
                &format!("/api/v1/experiments/{experiment}/client-tokens"),
                Some(ADMIN_TOKEN),
                &json!({ "note": note }),
            )
            .await;
        assert_eq!(response.status(), StatusCode::CREATED);
        let body: Value = response.json().await.expect("json");
        body["token"].as_str().expect("the token").to_string()
    }

    /// Queues a pair task of two stored segments with the given true returns.
    pub async fn seed_pair(&self, left_return: f64, right_return: f64) -> TaskId {
        self.seed_pair_wanting(left_return, right_return, 1).await
    }

    /// The same, wanting `redundancy` labels.
    pub async fn seed_pair_wanting(
        &self,
        left_return: f64,
        right_return: f64,
        redundancy: i64,
    ) -> TaskId {
        let experiment = ExperimentId(1);
        let left = self.seed_segment(experiment, left_return).await;
        let right = self.seed_segment(experiment, right_return).await;
        self.store()
            .insert_pair_task(experiment, left, right, 0.0, redundancy)
            .await
            .expect("task")
    }

    /// Queues a pair of real CartPole clips (20 frames, pole tilting by `tilt` radians).
    pub async fn seed_rendered_pair(&self, tilt: f32) -> TaskId {
        self.seed_rendered_pair_in(ExperimentId(1), tilt).await
    }

    /// The same, in another experiment.
    pub async fn seed_rendered_pair_in(&self, experiment: ExperimentId, tilt: f32) -> TaskId {
        let env = clicker::sim::make("cartpole").expect("cartpole");
        let mut ids = Vec::new();
        for side in [-1.0f32, 1.0] {
            let states: Vec<Vec<f32>> = (0..20)
                .map(|t| vec![side * 0.05 * t as f32, side * tilt * t as f32 / 20.0])
                .collect();
            let (w, h) = (
                clicker::render::DEFAULT_WIDTH,
                clicker::render::DEFAULT_HEIGHT,
            );
            let key = clicker::render::clip_key("cartpole", &states, w, h);
            let (png, meta) =
                clicker::render::render_filmstrip(env.as_ref(), &states, w, h).expect("clip");
            self.app
                .state
                .clips
                .write(&key, "png", &png)
                .expect("clip written");
            let data = json!({
                "env_seed": 1, "start_step": 0, "policy_version": 0,
                "observations": vec![vec![0.0f32; 4]; 20], "actions": vec![vec![1.0f32]; 20],
                "true_rewards": vec![1.0f32; 20], "render_states": states,
            });
            let id = self
                .store()
                .insert_segment(
                    experiment,
                    &NewSegment {
                        policy_version: 0,
                        env_seed: 1,
                        start_step: 0,
                        length: 20,
                        data_json: data.to_string(),
                        true_return: 20.0,
                        clip_key: key,
                        clip_meta_json: serde_json::to_string(&meta).expect("meta"),
                    },
                )
                .await
                .expect("segment");
            ids.push(id);
        }
        self.store()
            .insert_pair_task(experiment, ids[0], ids[1], 0.0, 1)
            .await
            .expect("task")
    }

    /// An experiment asking for `feedback`, otherwise with the default settings.
    pub async fn experiment_with(&self, name: &str, feedback: FeedbackMode) -> ExperimentId {
        self.experiment_configured(
            name,
            ExperimentConfig {
                feedback,
                ..Default::default()
            },
        )
        .await
    }

    /// A CartPole experiment named `name` with `config`.
    pub async fn experiment_configured(
        &self,
        name: &str,
        config: ExperimentConfig,
    ) -> ExperimentId {
        self.app
            .state
            .create_experiment(&clicker::http::CreateExperiment {
                name: name.into(),
                env: "cartpole".into(),
                config,
            })
            .await
            .expect("experiment")
            .id
    }

    /// A watch clip of `segments` consecutive rendered CartPole segments (20 steps each, the
    /// cart moving right all along, so every frame differs), played at `fps`; returns its id
    /// and its total frames.
    pub async fn seed_watch_clip(
        &self,
        experiment: ExperimentId,
        segments: usize,
        fps: f64,
    ) -> (WatchClipId, i64) {
        self.seed_watch_clip_rewarding(experiment, segments, fps, 1.0)
            .await
    }

    /// The same, with a hidden true reward of `reward` on every step (so each segment's true
    /// return is 20 × `reward`).
    pub async fn seed_watch_clip_rewarding(
        &self,
        experiment: ExperimentId,
        segments: usize,
        fps: f64,
        reward: f32,
    ) -> (WatchClipId, i64) {
        let env = clicker::sim::make("cartpole").expect("cartpole");
        let (w, h) = (
            clicker::render::DEFAULT_WIDTH,
            clicker::render::DEFAULT_HEIGHT,
        );
        let mut ids = Vec::new();
        let mut frames = 0i64;
        let mut steps_per_frame = 1;
        for s in 0..segments {
            let states: Vec<Vec<f32>> = (0..20)
                .map(|t| {
                    let step = (s * 20 + t) as f32;
                    vec![-2.0 + 0.03 * step, (step * 0.1).sin() * 0.2]
                })
                .collect();
            let key = clicker::render::clip_key("cartpole", &states, w, h);
            let (png, meta) =
                clicker::render::render_filmstrip(env.as_ref(), &states, w, h).expect("clip");
            self.app
                .state
                .clips
                .write(&key, "png", &png)
                .expect("clip written");
            frames += i64::from(meta.frames);
            steps_per_frame = i64::from(meta.steps_per_frame);
            let data = json!({
                "env_seed": 3, "start_step": s * 20, "policy_version": 1,
                "observations": vec![vec![0.0f32; 4]; 20], "actions": vec![vec![1.0f32]; 20],
                "true_rewards": vec![reward; 20], "render_states": states,
            });
            let id = self
                .store()
                .insert_segment(
                    experiment,
                    &NewSegment {
                        policy_version: 1,
                        env_seed: 3,
                        start_step: (s * 20) as i64,
                        length: 20,
                        data_json: data.to_string(),
                        true_return: 20.0 * f64::from(reward),
                        clip_key: key,
                        clip_meta_json: serde_json::to_string(&meta).expect("meta"),
                    },
                )
                .await
                .expect("segment");
            ids.push(id);
        }
        let clip = self
            .store()
            .insert_watch_clip(
                experiment,
                &NewWatchClip {
                    policy_version: 1,
                    h_version: 2,
                    fps,
                    frames,
                    steps_per_frame,
                    segment_ids: ids,
                },
            )
            .await
            .expect("watch clip");
        (clip, frames)
    }

    pub async fn seed_segment(&self, experiment: ExperimentId, true_return: f64) -> SegmentId {
        let key = rand_key();
        self.app
            .state
            .clips
            .write(&key, "png", b"\x89PNG fake clip")
            .expect("clip written");
        let data = json!({
            "env_seed": 1, "start_step": 0, "policy_version": 0,
            "observations": [[0.0, 0.0, 0.0, 0.0]], "actions": [[1.0]],
            "true_rewards": [true_return], "render_states": [[0.0, 0.0]],
        });
        self.store()
            .insert_segment(
                experiment,
                &NewSegment {
                    policy_version: 0,
                    env_seed: 1,
                    start_step: 0,
                    length: 1,
                    data_json: data.to_string(),
                    true_return,
                    clip_key: key,
                    clip_meta_json: json!({"frames": 1, "fps": 50.0, "width": 320, "height": 240, "columns": 1, "rows": 1}).to_string(),
                },
            )
            .await
            .expect("segment")
    }
}

fn rand_key() -> String {
    use std::sync::atomic::{AtomicU64, Ordering};
    static NEXT: AtomicU64 = AtomicU64::new(1);
    let n = NEXT.fetch_add(1, Ordering::SeqCst);
    clicker::http::hash_token(&format!("segment-{n}"))[..32].to_string()
}

// ---- dashboard helpers (tests/dashboard.rs) ----

/// A signed-in dashboard session: the cookie to send and the forms' anti-CSRF token.
pub struct AdminSession {
    pub cookie: String,
    pub csrf: String,
}

/// A client that shows redirects instead of following them.
/// Polls `probe` every 100 ms until it gives a value, or panics after `limit`.
pub async fn eventually<T, F: std::future::Future<Output = Option<T>>>(
    what: &str,
    limit: std::time::Duration,
    mut probe: impl FnMut() -> F,
) -> T {
    let start = std::time::Instant::now();
    loop {
        if let Some(value) = probe().await {
            return value;
        }
        assert!(start.elapsed() < limit, "timed out after {limit:?}: {what}");
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
}

pub fn no_redirects() -> reqwest::Client {
    reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .expect("client")
}

/// `application/x-www-form-urlencoded` body of `fields`.
pub fn form_body(fields: &[(&str, &str)]) -> String {
    fn encode(s: &str) -> String {
        s.bytes()
            .map(|b| match b {
                b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => {
                    (b as char).to_string()
                }
                b' ' => "+".to_string(),
                b => format!("%{b:02X}"),
            })
            .collect()
    }
    fields
        .iter()
        .map(|(k, v)| format!("{}={}", encode(k), encode(v)))
        .collect::<Vec<_>>()
        .join("&")
}

/// The value of the first `name="csrf"` hidden field of a page.
pub fn csrf_of(html: &str) -> Option<String> {
    let start = html.find("name=\"csrf\" value=\"")? + "name=\"csrf\" value=\"".len();
    let end = html[start..].find('"')?;
    Some(html[start..start + end].to_string())
}

impl TestApp {
    /// POSTs a form without following the redirect, with an optional Cookie header.
    pub async fn post_form(
        &self,
        path: &str,
        cookie: Option<&str>,
        fields: &[(&str, &str)],
    ) -> reqwest::Response {
        let mut req = no_redirects()
            .post(format!("{}{path}", self.url))
            .header("content-type", "application/x-www-form-urlencoded")
            .body(form_body(fields));
        if let Some(c) = cookie {
            req = req.header("cookie", c);
        }
        req.send().await.expect("request")
    }

    /// GETs a page without following the redirect, with an optional Cookie header.
    pub async fn get_page(&self, path: &str, cookie: Option<&str>) -> reqwest::Response {
        let mut req = no_redirects().get(format!("{}{path}", self.url));
        if let Some(c) = cookie {
            req = req.header("cookie", c);
        }
        req.send().await.expect("request")
    }

    /// A page's HTML, whatever the status.
    pub async fn page_text(&self, path: &str, cookie: Option<&str>) -> String {
        self.get_page(path, cookie)
            .await
            .text()
            .await
            .expect("a body")
    }

    /// Signs in to the dashboard with the admin token.
    /// Runs the pair oracle on `experiment` for up to `max_labels` labels with no idle
    /// timeout, and returns its report once it stops by itself (within 20 s).
    pub async fn pair_oracle_until_it_stops(
        &self,
        experiment: i64,
        max_labels: usize,
    ) -> clicker::oracle::PairReport {
        use clicker::oracle::{run_oracle, OracleOptions, OracleReport, OracleTeacher};
        let options = OracleOptions {
            url: self.url.clone(),
            admin_token: ADMIN_TOKEN.into(),
            teacher: OracleTeacher::parse("oracle").expect("teacher"),
            experiment: Some(experiment),
            max_labels: Some(max_labels),
            idle_timeout: None,
            delay: std::time::Duration::ZERO,
            seed: 0,
            expert: None,
            spill: false,
            real_time: false,
        };
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let report = tokio::time::timeout(
            std::time::Duration::from_secs(20),
            run_oracle(options, stop),
        )
        .await
        .expect("the oracle stops by itself")
        .expect("the oracle runs");
        let OracleReport::Pairs(report) = report else {
            panic!("a pair teacher reports pairs: {report:?}");
        };
        report
    }

    pub async fn admin_session(&self) -> AdminSession {
        let response = self
            .post_form("/admin/login", None, &[("token", ADMIN_TOKEN)])
            .await;
        assert_eq!(response.status(), StatusCode::SEE_OTHER);
        let set_cookie = response
            .headers()
            .get("set-cookie")
            .and_then(|v| v.to_str().ok())
            .expect("a cookie")
            .to_string();
        let cookie = set_cookie
            .split(';')
            .next()
            .expect("name=value")
            .to_string();
        let page = self.get_page("/admin", Some(&cookie)).await;
        assert_eq!(page.status(), StatusCode::OK);
        let csrf = csrf_of(&page.text().await.expect("body")).expect("a csrf field");
        AdminSession { cookie, csrf }
    }
}

/// An animated GIF of `frames` frames, `side` pixels square, with a moving bar.
pub fn gif(frames: u32, side: u32) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut encoder = image::codecs::gif::GifEncoder::new(&mut out);
        let frames = (0..frames).map(|i| {
            let mut image =
                image::RgbaImage::from_pixel(side, side, image::Rgba([250, 250, 250, 255]));
            for y in 0..side {
                image.put_pixel((i * 3) % side, y, image::Rgba([20, 60, 200, 255]));
            }
            image::Frame::from_parts(image, 0, 0, image::Delay::from_numer_denom_ms(40, 1))
        });
        encoder.encode_frames(frames).expect("gif encodes");
    }
    out
}

/// A multipart/form-data body with a `clip` file part and an optional `meta` JSON part.
pub fn multipart(clip: &[u8], meta: Option<&Value>) -> (String, Vec<u8>) {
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

impl TestApp {
    /// Uploads a clip to `…/experiments/{experiment}/{route}` ("segments" or "watch-clips")
    /// as a multipart form, with an optional `meta` JSON part.
    pub async fn upload_clip(
        &self,
        experiment: i64,
        route: &str,
        token: &str,
        clip: &[u8],
        meta: Option<&Value>,
    ) -> reqwest::Response {
        let (content_type, body) = multipart(clip, meta);
        self.http
            .post(format!(
                "{}/api/v1/experiments/{experiment}/{route}",
                self.url
            ))
            .bearer_auth(token)
            .header("content-type", content_type)
            .body(body)
            .send()
            .await
            .expect("request")
    }
}
