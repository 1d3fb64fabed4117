//! The crowd over real HTTP: invite links, Prolific and MTurk arrivals, instructions, quotas and completion codes, hand-out rules under concurrency, gold tasks and pausing.

mod common;

use clicker::config::ExperimentConfig;
use clicker::domain::{ExperimentId, TaskId};
use clicker::http::{CreateExperiment, CreateInvite};
use common::{TestApp, ADMIN_TOKEN};
use reqwest::header::{COOKIE, LOCATION, SET_COOKIE};
use reqwest::StatusCode;
use serde_json::{json, Value};
use std::collections::HashSet;

/// A browser without JavaScript: keeps the session cookie, does not follow redirects.
struct Browser {
    http: reqwest::Client,
    base: String,
    cookie: Option<String>,
}

impl Browser {
    fn new(app: &TestApp) -> Browser {
        Browser {
            http: reqwest::Client::builder()
                .redirect(reqwest::redirect::Policy::none())
                .build()
                .expect("client"),
            base: app.url.clone(),
            cookie: None,
        }
    }

    fn keep_cookie(&mut self, response: &reqwest::Response) {
        if let Some(set) = response.headers().get(SET_COOKIE) {
            let set = set.to_str().expect("cookie text").to_string();
            self.cookie = set.split(';').next().map(str::to_string);
        }
    }

    async fn get(&mut self, path: &str) -> reqwest::Response {
        let mut req = self.http.get(format!("{}{path}", self.base));
        if let Some(c) = &self.cookie {
            req = req.header(COOKIE, c);
        }
        let response = req.send().await.expect("request");
        self.keep_cookie(&response);
        response
    }

    async fn post_json(&mut self, path: &str, body: &Value) -> reqwest::Response {
        let mut req = self.http.post(format!("{}{path}", self.base)).json(body);
        if let Some(c) = &self.cookie {
            req = req.header(COOKIE, c);
        }
        req.send().await.expect("request")
    }

    async fn post_form(&mut self, path: &str, form: &[(&str, &str)]) -> reqwest::Response {
        let body: Vec<String> = form
            .iter()
            .map(|(k, v)| format!("{}={}", encode(k), encode(v)))
            .collect();
        let mut req = self
            .http
            .post(format!("{}{path}", self.base))
            .header("content-type", "application/x-www-form-urlencoded")
            .body(body.join("&"));
        if let Some(c) = &self.cookie {
            req = req.header(COOKIE, c);
        }
        req.send().await.expect("request")
    }

    async fn me(&mut self) -> Value {
        self.get("/api/v1/me").await.json().await.expect("me json")
    }
}

/// Percent-encodes everything but unreserved characters.
fn encode(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => {
                (b as char).to_string()
            }
            _ => format!("%{b:02X}"),
        })
        .collect()
}

fn location(response: &reqwest::Response) -> String {
    response
        .headers()
        .get(LOCATION)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string()
}

/// An experiment with the given settings (no worker runs in tests).
async fn experiment(app: &TestApp, name: &str, config: ExperimentConfig) -> ExperimentId {
    app.app
        .state
        .create_experiment(&CreateExperiment {
            name: name.into(),
            env: "cartpole".into(),
            config,
        })
        .await
        .expect("experiment created")
        .id
}

async fn invite(app: &TestApp, experiment: ExperimentId, max_uses: Option<i64>) -> String {
    app.app
        .state
        .create_invite(
            experiment,
            &CreateInvite {
                max_uses,
                ..Default::default()
            },
        )
        .await
        .expect("invite")
        .join_path()
}

async fn queue_pairs(
    app: &TestApp,
    experiment: ExperimentId,
    n: usize,
    redundancy: i64,
) -> Vec<TaskId> {
    let mut ids = Vec::new();
    for i in 0..n {
        let left = app.seed_segment(experiment, i as f64).await;
        let right = app.seed_segment(experiment, -(i as f64)).await;
        ids.push(
            app.store()
                .insert_pair_task(experiment, left, right, 0.0, redundancy)
                .await
                .expect("task"),
        );
    }
    ids
}

#[tokio::test]
async fn a_prolific_link_enrols_the_participant_with_their_ids_and_knows_them_again() {
    let app = TestApp::spawn().await;
    let id = experiment(&app, "study", ExperimentConfig::default()).await;
    let link = invite(&app, id, None).await;
    let mut browser = Browser::new(&app);
    let response = browser
        .get(&format!(
            "{link}?PROLIFIC_PID=5f0c1a2b3c4d5e6f7a8b9c0d&STUDY_ID=study42&SESSION_ID=sess7"
        ))
        .await;
    assert_eq!(response.status(), StatusCode::SEE_OTHER);
    assert_eq!(
        location(&response),
        format!("/label?experiment={id}&joined=1")
    );
    let set_cookie = response.headers()[SET_COOKIE].to_str().unwrap().to_string();
    assert!(set_cookie.contains("HttpOnly"), "{set_cookie}");
    assert!(set_cookie.contains("SameSite=Lax"), "{set_cookie}");
    let me = browser.me().await;
    let trainer = me["id"].as_i64().unwrap();

    let stats = app.store().trainer_stats(id).await.unwrap();
    assert_eq!(stats.len(), 1);
    assert_eq!(stats[0].platform.as_deref(), Some("prolific"));
    assert_eq!(
        stats[0].external_id.as_deref(),
        Some("5f0c1a2b3c4d5e6f7a8b9c0d")
    );
    // The id is in external_id alone: a trainers file without that column names nobody.
    assert_eq!(stats[0].display_name, "prolific participant");
    // The visit's ids are in the trainers export, to match Prolific's submissions.
    assert_eq!(stats[0].study_id.as_deref(), Some("study42"));
    assert_eq!(stats[0].session_id.as_deref(), Some("sess7"));
    assert!(stats[0].enrolled_at.is_some());
    let enrolment = &app
        .store()
        .enrolments_of(clicker::domain::TrainerId(trainer))
        .await
        .unwrap()[0];
    assert_eq!(enrolment.study_id.as_deref(), Some("study42"));
    assert_eq!(enrolment.session_id.as_deref(), Some("sess7"));

    // The same participant on another device is the same trainer, and the invite counts once.
    let mut phone = Browser::new(&app);
    let again = phone
        .get(&format!("{link}?PROLIFIC_PID=5f0c1a2b3c4d5e6f7a8b9c0d"))
        .await;
    assert_eq!(again.status(), StatusCode::SEE_OTHER);
    assert_eq!(phone.me().await["id"].as_i64().unwrap(), trainer);
    assert_eq!(browser.me().await["id"].as_i64().unwrap(), trainer);
    let invites = app.store().list_invites(id).await.unwrap();
    assert_eq!(invites[0].uses, 1);
}

#[tokio::test]
async fn invite_links_refuse_when_used_up_expired_revoked_or_unknown() {
    let app = TestApp::spawn().await;
    let id = experiment(&app, "study", ExperimentConfig::default()).await;
    let single = invite(&app, id, Some(1)).await;
    assert_eq!(
        Browser::new(&app).get(&single).await.status(),
        StatusCode::SEE_OTHER
    );
    let second = Browser::new(&app).get(&single).await;
    assert_eq!(second.status(), StatusCode::GONE);
    assert!(second.text().await.unwrap().contains("used as many times"));

    assert_eq!(
        Browser::new(&app).get("/join/not-a-code").await.status(),
        StatusCode::NOT_FOUND
    );

    let revoked = app
        .app
        .state
        .create_invite(id, &CreateInvite::default())
        .await
        .unwrap();
    app.store().revoke_invite(revoked.invite.id).await.unwrap();
    assert_eq!(
        Browser::new(&app).get(&revoked.join_path()).await.status(),
        StatusCode::GONE
    );

    let bad = app
        .app
        .state
        .create_invite(
            id,
            &CreateInvite {
                expires_in_hours: Some(-1.0),
                ..Default::default()
            },
        )
        .await;
    assert!(bad.is_err(), "a negative lifetime is refused");
    // A link whose lifetime (about a second here) has run out.
    let brief = app
        .app
        .state
        .create_invite(
            id,
            &CreateInvite {
                expires_in_hours: Some(0.0003),
                ..Default::default()
            },
        )
        .await
        .unwrap();
    tokio::time::sleep(std::time::Duration::from_millis(1300)).await;
    let expired = Browser::new(&app).get(&brief.join_path()).await;
    assert_eq!(expired.status(), StatusCode::GONE);
    assert!(expired.text().await.unwrap().contains("has expired"));

    // A platform id with odd characters is a 400 page, not an enrolment.
    let multi = invite(&app, id, None).await;
    let odd = Browser::new(&app)
        .get(&format!("{multi}?PROLIFIC_PID=%3Cscript%3E"))
        .await;
    assert_eq!(odd.status(), StatusCode::BAD_REQUEST);
}

#[tokio::test]
async fn an_mturk_preview_does_not_enrol_anyone() {
    let app = TestApp::spawn().await;
    let id = experiment(&app, "hit", ExperimentConfig::default()).await;
    let link = invite(&app, id, None).await;
    let preview = Browser::new(&app)
        .get(&format!(
            "{link}?workerId=A1B2C3&hitId=H1&assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE"
        ))
        .await;
    assert_eq!(preview.status(), StatusCode::OK);
    assert!(preview.text().await.unwrap().contains("Accept the HIT"));
    assert!(app.store().trainer_stats(id).await.unwrap().is_empty());
    let accepted = Browser::new(&app)
        .get(&format!("{link}?workerId=A1B2C3&hitId=H1&assignmentId=AS9"))
        .await;
    assert_eq!(accepted.status(), StatusCode::SEE_OTHER);
    let stats = app.store().trainer_stats(id).await.unwrap();
    assert_eq!(stats[0].platform.as_deref(), Some("mturk"));
}

#[tokio::test]
async fn instructions_come_first_and_need_the_form_token() {
    let app = TestApp::spawn().await;
    let config = ExperimentConfig {
        instructions: "# Balance the pole\n\nPrefer the clip where the pole stays **upright**.\n\n<script>alert(1)</script> [x](javascript:alert(1))".into(),
        ..Default::default()
    };
    let id = experiment(&app, "with-instructions", config).await;
    let mut browser = Browser::new(&app);
    let joined = browser.get(&invite(&app, id, None).await).await;
    let label = browser.get(&location(&joined)).await;
    assert_eq!(label.status(), StatusCode::SEE_OTHER);
    assert_eq!(location(&label), format!("/instructions?experiment={id}"));
    let page = browser.get(&location(&label)).await.text().await.unwrap();
    assert!(page.contains("<strong>upright</strong>"), "{page}");
    assert!(
        !page.contains("<script>alert"),
        "raw HTML must not pass: {page}"
    );
    assert!(
        !page.contains("href=\"javascript:"),
        "script links must not pass: {page}"
    );
    let csrf = page
        .split("name=\"csrf\" value=\"")
        .nth(1)
        .and_then(|rest| rest.split('"').next())
        .expect("csrf field")
        .to_string();
    let experiment_field = id.to_string();

    let forged = browser
        .post_form(
            "/instructions",
            &[("experiment", &experiment_field), ("csrf", "wrong")],
        )
        .await;
    assert_eq!(forged.status(), StatusCode::FORBIDDEN);
    // A form without its experiment is a page saying so, not axum's plain-text 422.
    let mangled = browser.post_form("/instructions", &[("csrf", &csrf)]).await;
    assert_eq!(mangled.status(), StatusCode::BAD_REQUEST);
    let page = mangled.text().await.unwrap();
    assert!(
        page.contains("Bad form") && page.contains("experiment"),
        "{page}"
    );
    assert_eq!(
        location(&browser.get(&format!("/label?experiment={id}")).await),
        format!("/instructions?experiment={id}"),
        "a forged form changes nothing"
    );

    let read = browser
        .post_form(
            "/instructions",
            &[("experiment", &experiment_field), ("csrf", &csrf)],
        )
        .await;
    assert_eq!(read.status(), StatusCode::SEE_OTHER);
    let label = browser.get(&format!("/label?experiment={id}")).await;
    assert_eq!(label.status(), StatusCode::OK);
}

#[tokio::test]
async fn the_completion_code_is_shown_at_the_quota_and_tasks_stop() {
    let app = TestApp::spawn().await;
    let config = ExperimentConfig {
        quota: Some(2),
        completion_code: Some("C0DE42".into()),
        ..Default::default()
    };
    let id = experiment(&app, "quota", config).await;
    queue_pairs(&app, id, 4, 1).await;
    let mut browser = Browser::new(&app);
    browser
        .get(&format!(
            "{}?PROLIFIC_PID=abc123",
            invite(&app, id, None).await
        ))
        .await;
    let done = browser.get(&format!("/done?experiment={id}")).await;
    assert!(
        !done.text().await.unwrap().contains("C0DE42"),
        "not before the quota"
    );

    let mut last = Value::Null;
    for _ in 0..2 {
        let task: Value = browser
            .get("/api/v1/tasks/next")
            .await
            .json()
            .await
            .unwrap();
        assert_eq!(task["experiment_id"].as_i64(), Some(id.0));
        let response = browser
            .post_json(
                &format!("/api/v1/tasks/{}/label", task["id"]),
                &json!({"choice": "left"}),
            )
            .await;
        assert_eq!(response.status(), StatusCode::CREATED);
        last = response.json().await.unwrap();
    }
    assert_eq!(last["progress"]["completed"], true);
    assert_eq!(last["done_url"], format!("/done?experiment={id}"));

    let next = browser.get("/api/v1/tasks/next").await;
    assert_eq!(
        next.status(),
        StatusCode::NO_CONTENT,
        "no tasks past the quota"
    );
    assert_eq!(
        next.headers()["x-clicker-done"],
        format!("/done?experiment={id}").as_str()
    );
    let done = browser
        .get(&format!("/done?experiment={id}"))
        .await
        .text()
        .await
        .unwrap();
    assert!(done.contains("C0DE42"), "{done}");
    assert!(
        done.contains("app.prolific.com/submissions/complete?cc=C0DE42"),
        "{done}"
    );
    let stats = app.store().trainer_stats(id).await.unwrap();
    assert!(stats[0].completed_at.is_some());
    let label = browser.get(&format!("/label?experiment={id}")).await;
    assert_eq!(location(&label), format!("/done?experiment={id}"));
    // Naming an open task's id is no way past the quota.
    let open = queue_pairs(&app, id, 1, 1).await[0];
    let past = browser
        .post_json(
            &format!("/api/v1/tasks/{open}/label"),
            &json!({"choice": "left"}),
        )
        .await;
    assert_eq!(past.status(), StatusCode::CONFLICT);
    let body: Value = past.json().await.unwrap();
    let message = body["error"]["message"].as_str().unwrap();
    assert!(
        message.contains("the 2 labels this study asks for"),
        "{message}"
    );
    assert_eq!(app.store().count_labels(id).await.unwrap(), 2);
}

#[tokio::test]
async fn in_a_paused_experiment_only_a_trainer_holding_a_task_may_answer_it() {
    let app = TestApp::spawn().await;
    let id = experiment(&app, "paused", ExperimentConfig::default()).await;
    let tasks = queue_pairs(&app, id, 2, 1).await;
    let holder = app.new_trainer("holder").await;
    let other = app.new_trainer("other").await;
    let held: Value = app
        .get_json(
            &format!("/api/v1/tasks/next?experiment={id}"),
            Some(&holder),
        )
        .await;
    let held = held["id"].as_i64().unwrap();
    let paused = app
        .post_json(
            &format!("/api/v1/experiments/{id}/pause"),
            Some(ADMIN_TOKEN),
            &json!({}),
        )
        .await;
    assert_eq!(paused.status(), StatusCode::OK);
    let not_held = tasks.iter().find(|t| t.0 != held).unwrap();
    let refused = app
        .post_json(
            &format!("/api/v1/tasks/{not_held}/label"),
            Some(&other),
            &json!({"choice": "left"}),
        )
        .await;
    assert_eq!(refused.status(), StatusCode::CONFLICT);
    let body: Value = refused.json().await.unwrap();
    let message = body["error"]["message"].as_str().unwrap();
    assert!(message.contains("paused"), "{message}");
    // The answer of someone who was handed the task before the pause is kept.
    let kept = app
        .post_json(
            &format!("/api/v1/tasks/{held}/label"),
            Some(&holder),
            &json!({"choice": "right"}),
        )
        .await;
    assert_eq!(kept.status(), StatusCode::CREATED);
    assert_eq!(app.store().count_labels(id).await.unwrap(), 1);
}

#[tokio::test]
async fn many_trainers_at_once_never_share_a_lease_and_never_see_false_no_tasks() {
    let app = TestApp::spawn_with(|c| c.lease_ttl_secs = 600).await;
    let id = experiment(&app, "crowd", ExperimentConfig::default()).await;
    const TASKS: usize = 30;
    const TRAINERS: usize = 40;
    const REDUNDANCY: i64 = 2;
    queue_pairs(&app, id, TASKS, REDUNDANCY).await;
    let mut tokens = Vec::new();
    for i in 0..TRAINERS {
        tokens.push(app.new_trainer(&format!("t{i}")).await);
    }
    // Round 1: everyone asks at once. 30 tasks × redundancy 2 = 60 slots ≥ 40 trainers,
    // so every single trainer must get a task.
    let leases = futures_all(&app, &tokens, id).await;
    let got: Vec<i64> = leases.iter().flatten().copied().collect();
    assert_eq!(
        got.len(),
        TRAINERS,
        "someone was told 'no tasks' while free ones existed"
    );
    let mut per_task = std::collections::HashMap::new();
    for task in &got {
        *per_task.entry(*task).or_insert(0) += 1;
    }
    assert!(
        per_task.values().all(|n| *n <= REDUNDANCY),
        "a task was leased more often than its redundancy: {per_task:?}"
    );
    // Round 2: the same trainers ask again while holding leases: each keeps their own task.
    let again = futures_all(&app, &tokens, id).await;
    assert_eq!(
        again, leases,
        "a trainer holding a lease gets the same task back"
    );

    // Everyone labels their task; then all ask again: the remaining 20 slots go to 20 of
    // them, each to a trainer who has not labelled that task, with no task over-leased.
    for (token, task) in tokens.iter().zip(&leases) {
        let response = app
            .post_json(
                &format!("/api/v1/tasks/{}/label", task.unwrap()),
                Some(token),
                &json!({"choice": "right"}),
            )
            .await;
        assert_eq!(response.status(), StatusCode::CREATED);
    }
    let third = futures_all(&app, &tokens, id).await;
    let handed: Vec<(usize, i64)> = third
        .iter()
        .enumerate()
        .filter_map(|(i, t)| t.map(|t| (i, t)))
        .collect();
    let slots_left = TASKS as i64 * REDUNDANCY - TRAINERS as i64;
    assert_eq!(handed.len() as i64, slots_left.min(TRAINERS as i64));
    for (trainer, task) in &handed {
        assert_ne!(Some(*task), leases[*trainer], "nobody labels a task twice");
    }
    let distinct: HashSet<i64> = handed.iter().map(|(_, t)| *t).collect();
    let mut counts = std::collections::HashMap::new();
    for (_, t) in &handed {
        *counts.entry(*t).or_insert(0i64) += 1;
    }
    for t in distinct {
        let labelled = per_task.get(&t).copied().unwrap_or(0);
        assert!(labelled + counts[&t] <= REDUNDANCY, "task {t} over-handed");
    }
}

/// Every trainer asks for the next task at the same moment; the task id each got.
async fn futures_all(app: &TestApp, tokens: &[String], id: ExperimentId) -> Vec<Option<i64>> {
    let mut handles = Vec::new();
    for token in tokens {
        let (http, url, token) = (app.http.clone(), app.url.clone(), token.clone());
        handles.push(tokio::spawn(async move {
            let response = http
                .get(format!("{url}/api/v1/tasks/next?experiment={id}"))
                .bearer_auth(token)
                .send()
                .await
                .expect("request");
            match response.status() {
                StatusCode::NO_CONTENT => None,
                StatusCode::OK => {
                    let task: Value = response.json().await.expect("json");
                    task["id"].as_i64()
                }
                other => panic!("next answered {other}"),
            }
        }));
    }
    let mut out = Vec::new();
    for handle in handles {
        out.push(handle.await.expect("task"));
    }
    out
}

#[tokio::test]
async fn a_skipped_task_comes_back_only_after_the_others() {
    let app = TestApp::spawn().await;
    let id = experiment(&app, "skips", ExperimentConfig::default()).await;
    let tasks = queue_pairs(&app, id, 3, 1).await;
    let token = app.new_trainer("skipper").await;
    let next = |app: &TestApp, token: String| {
        let (http, url) = (app.http.clone(), app.url.clone());
        async move {
            let task: Value = http
                .get(format!("{url}/api/v1/tasks/next?experiment={id}"))
                .bearer_auth(token)
                .send()
                .await
                .unwrap()
                .json()
                .await
                .unwrap();
            task["id"].as_i64().unwrap()
        }
    };
    let first = next(&app, token.clone()).await;
    assert_eq!(first, tasks[0].0);
    let skipped = app
        .post_json(
            &format!("/api/v1/tasks/{first}/skip"),
            Some(&token),
            &json!({}),
        )
        .await;
    assert_eq!(skipped.status(), StatusCode::OK);
    // Another trainer can have it at once: the lease was given back.
    let other = app.new_trainer("other").await;
    assert_eq!(next(&app, other).await, first);
    // The skipper gets the others first; the skipped one only when nothing else is left.
    let second = next(&app, token.clone()).await;
    assert_ne!(second, first);
    app.post_json(
        &format!("/api/v1/tasks/{second}/label"),
        Some(&token),
        &json!({"choice": "left"}),
    )
    .await;
    let third = next(&app, token.clone()).await;
    assert_ne!(third, first);
    assert_eq!(
        app.post_json("/api/v1/tasks/999999/skip", Some(&token), &json!({}))
            .await
            .status(),
        StatusCode::NOT_FOUND
    );
    // The trainers table counts the pairs each trainer passed on, each once.
    app.post_json(
        &format!("/api/v1/tasks/{first}/skip"),
        Some(&token),
        &json!({}),
    )
    .await;
    let stats = app.store().trainer_stats(id).await.unwrap();
    let skips: Vec<(&str, i64)> = stats
        .iter()
        .map(|t| (t.display_name.as_str(), t.skips))
        .collect();
    assert_eq!(skips, [("skipper", 1)]);
}

#[tokio::test]
async fn an_expired_lease_returns_the_task_to_the_pool() {
    let app = TestApp::spawn_with(|c| c.lease_ttl_secs = 1).await;
    let id = experiment(&app, "ttl", ExperimentConfig::default()).await;
    let tasks = queue_pairs(&app, id, 1, 1).await;
    let a = app.new_trainer("a").await;
    let b = app.new_trainer("b").await;
    let path = format!("/api/v1/tasks/next?experiment={id}");
    assert_eq!(app.get(&path, Some(&a)).await.status(), StatusCode::OK);
    assert_eq!(
        app.get(&path, Some(&b)).await.status(),
        StatusCode::NO_CONTENT,
        "leased to a"
    );
    tokio::time::sleep(std::time::Duration::from_millis(1100)).await;
    let response = app.get(&path, Some(&b)).await;
    assert_eq!(response.status(), StatusCode::OK);
    let task: Value = response.json().await.unwrap();
    assert_eq!(task["id"].as_i64(), Some(tasks[0].0));
}

#[tokio::test]
async fn gold_is_shown_once_to_each_trainer_and_a_trainer_failing_it_is_paused() {
    let app = TestApp::spawn().await;
    let config = ExperimentConfig {
        gold_rate: 0.5,
        pause_below_gold_accuracy: Some(0.6),
        min_gold_labels: 2,
        ..Default::default()
    };
    let id = experiment(&app, "gold", config).await;
    let plain = queue_pairs(&app, id, 6, 3).await;
    let gold = queue_pairs(&app, id, 3, 1).await;
    // An admin marks three tasks gold: "left" is right (left has the higher return).
    for task in &gold {
        let marked = app
            .post_json(
                &format!("/api/v1/tasks/{task}/gold"),
                Some(ADMIN_TOKEN),
                &json!({"answer": "left"}),
            )
            .await;
        assert_eq!(marked.status(), StatusCode::OK);
    }
    let trainer_token = app.new_trainer("trainer").await;
    assert_eq!(
        app.post_json(
            &format!("/api/v1/tasks/{}/gold", gold[0]),
            Some(&trainer_token),
            &json!({"answer": "left"}),
        )
        .await
        .status(),
        StatusCode::FORBIDDEN,
        "trainers cannot mark gold"
    );
    assert_eq!(
        app.post_json(
            &format!("/api/v1/tasks/{}/gold", gold[0]),
            Some(ADMIN_TOKEN),
            &json!({"answer": "cant_tell"}),
        )
        .await
        .status(),
        StatusCode::UNPROCESSABLE_ENTITY
    );
    assert_eq!(
        app.store().count_open_tasks(id).await.unwrap(),
        6,
        "gold is not queue depth"
    );

    // Two careful trainers and one who always answers "right".
    let careful: Vec<String> = vec![app.new_trainer("c1").await, app.new_trainer("c2").await];
    let careless = app.new_trainer("careless").await;
    let gold_ids: HashSet<i64> = gold.iter().map(|t| t.0).collect();
    let mut gold_seen = std::collections::HashMap::<String, Vec<i64>>::new();
    for (token, choice) in careful
        .iter()
        .map(|t| (t, "left"))
        .chain(std::iter::once((&careless, "right")))
    {
        for _ in 0..9 {
            let response = app
                .get(&format!("/api/v1/tasks/next?experiment={id}"), Some(token))
                .await;
            if response.status() != StatusCode::OK {
                assert_eq!(
                    response.status(),
                    StatusCode::FORBIDDEN,
                    "paused, not a 500"
                );
                break;
            }
            let task: Value = response.json().await.unwrap();
            let task_id = task["id"].as_i64().unwrap();
            if gold_ids.contains(&task_id) {
                gold_seen.entry(token.clone()).or_default().push(task_id);
            }
            app.post_json(
                &format!("/api/v1/tasks/{task_id}/label"),
                Some(token),
                &json!({"choice": choice}),
            )
            .await;
        }
    }
    // Gold never closes: both careful trainers saw all three, each once.
    for token in &careful {
        let mut seen = gold_seen[token].clone();
        seen.sort();
        seen.dedup();
        assert_eq!(seen.len(), gold_seen[token].len(), "gold shown twice");
        assert_eq!(seen.len(), 3, "every trainer gets every gold task");
    }
    let stats = app.store().trainer_stats(id).await.unwrap();
    let by_name = |name: &str| stats.iter().find(|s| s.display_name == name).unwrap();
    assert_eq!(by_name("c1").gold_accuracy(), Some(1.0));
    assert_eq!(by_name("c1").status, clicker::store::TrainerStatus::Active);
    let bad = by_name("careless");
    assert_eq!(bad.gold_accuracy(), Some(0.0));
    assert_eq!(bad.status, clicker::store::TrainerStatus::Paused);
    assert!(bad
        .status_reason
        .as_deref()
        .unwrap()
        .contains("gold accuracy"));
    assert!(bad.labels < 9, "paused before running out of tasks");
    // The pause is in the trainer's history, made by the rule in this experiment.
    let history = app.store().status_changes_in(id).await.unwrap();
    assert_eq!(history.len(), 1, "{history:?}");
    assert_eq!(history[0].trainer_id, bad.trainer_id);
    assert_eq!(
        history[0].changed_by,
        clicker::store::ChangedBy::QualityRule
    );
    assert_eq!(history[0].experiment_id, Some(id));
    assert_eq!(history[0].reason, bad.status_reason);
    // Agreement: the careful two agree on the gold they share, the careless one does not.
    assert!(by_name("c1").agreement().unwrap() > by_name("careless").agreement().unwrap_or(0.0));
    // The API shows the same table as the dashboard.
    let table: Value = app
        .get_json(
            &format!("/api/v1/experiments/{id}/trainers"),
            Some(ADMIN_TOKEN),
        )
        .await;
    let row = table["trainers"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["display_name"] == "careless")
        .expect("careless in the table");
    assert_eq!(row["gold_accuracy"], 0.0);
    assert_eq!(row["status"], "paused");
    // A page at a time: every trainer once, in the table's order.
    let all = table["trainers"].as_array().unwrap().clone();
    assert!(all.len() > 2, "enough trainers for more than one page");
    assert_eq!(table["total"], all.len());
    assert_eq!(table["next_offset"], Value::Null);
    let mut paged = Vec::new();
    let mut offset = Some(0);
    while let Some(at) = offset {
        let page: Value = app
            .get_json(
                &format!("/api/v1/experiments/{id}/trainers?offset={at}&limit=2"),
                Some(ADMIN_TOKEN),
            )
            .await;
        assert!(page["trainers"].as_array().unwrap().len() <= 2);
        paged.extend(page["trainers"].as_array().unwrap().iter().cloned());
        offset = page["next_offset"].as_u64();
    }
    assert_eq!(paged, all);
    for bad in ["limit=0", "limit=5001", "offset=-1", "limit=many"] {
        let response = app
            .get(
                &format!("/api/v1/experiments/{id}/trainers?{bad}"),
                Some(ADMIN_TOKEN),
            )
            .await;
        assert_eq!(response.status(), StatusCode::BAD_REQUEST, "{bad}");
    }
    assert_eq!(
        app.get(
            &format!("/api/v1/experiments/{id}/trainers"),
            Some(&careful[0])
        )
        .await
        .status(),
        StatusCode::FORBIDDEN
    );
    // A paused trainer's labels are refused too.
    let response = app
        .post_json(
            &format!("/api/v1/tasks/{}/label", plain[5]),
            Some(&careless),
            &json!({"choice": "left"}),
        )
        .await;
    assert_eq!(response.status(), StatusCode::FORBIDDEN);
}

#[tokio::test]
async fn each_task_gets_its_redundancy_from_different_trainers() {
    let app = TestApp::spawn().await;
    let id = experiment(&app, "redundant", ExperimentConfig::default()).await;
    let tasks = queue_pairs(&app, id, 1, 3).await;
    let mut trainers = Vec::new();
    for i in 0..4 {
        trainers.push(app.new_trainer(&format!("r{i}")).await);
    }
    let path = format!("/api/v1/tasks/next?experiment={id}");
    for token in &trainers[..3] {
        let task: Value = app.get_json(&path, Some(token)).await;
        assert_eq!(task["id"].as_i64(), Some(tasks[0].0));
        let response = app
            .post_json(
                &format!("/api/v1/tasks/{}/label", tasks[0]),
                Some(token),
                &json!({"choice": "equal"}),
            )
            .await;
        assert_eq!(response.status(), StatusCode::CREATED);
        assert_eq!(
            app.get(&path, Some(token)).await.status(),
            StatusCode::NO_CONTENT,
            "never the same task twice to one trainer"
        );
    }
    assert_eq!(
        app.get(&path, Some(&trainers[3])).await.status(),
        StatusCode::NO_CONTENT,
        "three labels were wanted and given"
    );
    // Nor can a fourth label be posted past the redundancy without a lease.
    let extra = app
        .post_json(
            &format!("/api/v1/tasks/{}/label", tasks[0]),
            Some(&trainers[3]),
            &json!({"choice": "left"}),
        )
        .await;
    assert_eq!(extra.status(), StatusCode::CONFLICT);
    let body: Value = extra.json().await.unwrap();
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("all the labels it wants"),
        "{body}"
    );
    assert_eq!(app.store().count_labels(id).await.unwrap(), 3);
}

/// The message of a 409 that says nothing more will come (code `closed`).
async fn error_message(response: reqwest::Response) -> String {
    let body: Value = response.json().await.expect("json error");
    assert_eq!(body["error"]["code"], "closed", "{body}");
    body["error"]["message"]
        .as_str()
        .expect("error message")
        .to_string()
}

#[tokio::test]
async fn once_no_pair_will_come_next_says_why_instead_of_nothing_yet() {
    let app = TestApp::spawn().await;
    let token = app.new_trainer("t").await;
    let config = ExperimentConfig {
        total_labels: Some(2),
        ..ExperimentConfig::default()
    };
    let id = experiment(&app, "two labels", config).await;
    let mut unlabelled = queue_pairs(&app, id, 3, 1).await;
    let path = format!("/api/v1/tasks/next?experiment={}", id.0);
    for _ in 0..2 {
        let task: Value = app
            .get(&path, Some(&token))
            .await
            .json()
            .await
            .expect("task");
        unlabelled.retain(|t| Some(t.0) != task["id"].as_i64());
        let labelled = app
            .post_json(
                &format!("/api/v1/tasks/{}/label", task["id"]),
                Some(&token),
                &json!({"choice": "left"}),
            )
            .await;
        assert_eq!(labelled.status(), StatusCode::CREATED);
    }
    // All the labels it asks for are in while it still runs (PPO may train on): 409.
    let done = app.get(&path, Some(&token)).await;
    assert_eq!(done.status(), StatusCode::CONFLICT);
    let message = error_message(done).await;
    assert!(message.contains("has all the 2 labels"), "{message}");
    // Nor does a task it was never handed take a third label by its id.
    assert_eq!(unlabelled.len(), 1);
    let unasked = app
        .post_json(
            &format!("/api/v1/tasks/{}/label", unlabelled[0].0),
            Some(&token),
            &json!({"choice": "left"}),
        )
        .await;
    assert_eq!(unasked.status(), StatusCode::CONFLICT);
    let body: Value = unasked.json().await.expect("json error");
    let message = body["error"]["message"].as_str().expect("message");
    assert!(
        message.contains("all the 2 labels it asks for"),
        "{message}"
    );
    assert_eq!(app.store().label_ids(id).await.expect("labels").len(), 2);

    // A running experiment with labels to come: nothing yet is still 204, paused too.
    let open = experiment(&app, "open", ExperimentConfig::default()).await;
    let open_path = format!("/api/v1/tasks/next?experiment={}", open.0);
    assert_eq!(
        app.get(&open_path, Some(&token)).await.status(),
        StatusCode::NO_CONTENT
    );
    let store = app.store();
    let waiting = |r: &reqwest::Response| {
        r.headers()
            .get("x-clicker-waiting")
            .map(|v| v.to_str().expect("ascii").to_string())
    };
    let nothing_yet = app.get(&open_path, Some(&token)).await;
    assert_eq!(waiting(&nothing_yet), None);
    store
        .set_experiment_status(open, clicker::store::ExperimentStatus::Paused, None)
        .await
        .expect("paused");
    let paused = app.get(&open_path, Some(&token)).await;
    assert_eq!(paused.status(), StatusCode::NO_CONTENT);
    assert_eq!(
        waiting(&paused).as_deref(),
        Some(
            format!(
                "experiment {} is paused by its researcher; pairs come again when it resumes",
                open.0
            )
            .as_str()
        )
    );
    // Named by no experiment, a trainer waits while any experiment may still want pairs
    // (the default one, running: no reason to give).
    let any = app.get("/api/v1/tasks/next", Some(&token)).await;
    assert_eq!(any.status(), StatusCode::NO_CONTENT);
    assert_eq!(waiting(&any), None);

    // Failed: its researcher may resume it, so a wait, with why, as a pause is.
    store
        .set_experiment_status(open, clicker::store::ExperimentStatus::Failed, None)
        .await
        .expect("status");
    let failed = app.get(&open_path, Some(&token)).await;
    assert_eq!(failed.status(), StatusCode::NO_CONTENT);
    assert!(
        waiting(&failed).is_some_and(|why| why.contains("stopped on an error")),
        "{:?}",
        waiting(&failed)
    );
    // Finished, or asking for presses only: 409 each, naming why.
    store
        .set_experiment_status(open, clicker::store::ExperimentStatus::Finished, None)
        .await
        .expect("status");
    let refused = app.get(&open_path, Some(&token)).await;
    assert_eq!(refused.status(), StatusCode::CONFLICT);
    let message = error_message(refused).await;
    assert!(message.contains("is finished"), "{message}");
    let presses = app
        .experiment_with("presses", clicker::config::FeedbackMode::Evaluative)
        .await;
    let refused = app
        .get(
            &format!("/api/v1/tasks/next?experiment={}", presses.0),
            Some(&token),
        )
        .await;
    assert_eq!(refused.status(), StatusCode::CONFLICT);
    assert!(error_message(refused).await.contains("/watch"));

    // The default experiment (1) is the last that may want pairs; once it is finished,
    // a trainer who names none hears why from every experiment.
    store
        .set_experiment_status(
            ExperimentId(1),
            clicker::store::ExperimentStatus::Finished,
            None,
        )
        .await
        .expect("finished");
    let refused = app.get("/api/v1/tasks/next", Some(&token)).await;
    assert_eq!(refused.status(), StatusCode::CONFLICT);
    let message = error_message(refused).await;
    assert!(
        message.starts_with("no experiment asks for comparisons of pairs any more")
            && message.contains(&format!("experiment {} has all the 2 labels", id.0))
            && message.contains(&format!(
                "experiment {} asks for good / bad presses",
                presses.0
            )),
        "{message}"
    );
}

#[tokio::test]
async fn the_pair_oracle_stops_once_the_experiment_has_all_its_labels() {
    let app = TestApp::spawn().await;
    let config = ExperimentConfig {
        total_labels: Some(3),
        ..ExperimentConfig::default()
    };
    let id = experiment(&app, "three labels", config).await;
    queue_pairs(&app, id, 3, 1).await;
    // More than the experiment asks for, and no idle timeout: only the 409 ends it.
    let report = app.pair_oracle_until_it_stops(id.0, 50).await;
    assert_eq!(report.labels, 3);
    assert_eq!(app.store().count_labels(id).await.expect("count"), 3);
}

#[tokio::test]
async fn the_pair_oracle_waits_out_its_rate_limit_instead_of_stopping() {
    // 2 requests a second after a burst of 4: 12 labels (24 trainer requests) run into
    // 429s, which the oracle waits out by their Retry-After.
    let app = TestApp::spawn_with(|c| {
        c.trainer_requests_per_s = 2;
        c.trainer_burst = 4;
    })
    .await;
    let config = ExperimentConfig {
        total_labels: Some(6),
        ..ExperimentConfig::default()
    };
    let id = experiment(&app, "rate limited", config).await;
    queue_pairs(&app, id, 6, 1).await;
    let report = app.pair_oracle_until_it_stops(id.0, 50).await;
    assert_eq!(report.labels, 6);
    assert_eq!(app.store().count_labels(id).await.expect("count"), 6);
}

#[tokio::test]
async fn the_pair_oracle_stops_once_its_trainer_has_met_the_quota() {
    let app = TestApp::spawn().await;
    let config = ExperimentConfig {
        quota: Some(2),
        completion_code: Some("C0DE".into()),
        ..ExperimentConfig::default()
    };
    let id = experiment(&app, "quota of two", config).await;
    queue_pairs(&app, id, 5, 1).await;
    // More than its quota, and no idle timeout: only the quota's 204 ends it.
    let report = app.pair_oracle_until_it_stops(id.0, 50).await;
    assert_eq!(report.labels, 2);
    let stats = app.store().trainer_stats(id).await.unwrap();
    assert!(stats[0].completed_at.is_some(), "{stats:?}");
}

#[tokio::test]
async fn agreement_and_median_time_count_each_label_against_the_others_on_its_task() {
    use clicker::domain::Choice::{CantTell, Left, Right};
    use clicker::store::{NewLabel, Role};
    let app = TestApp::spawn().await;
    let store = app.store();
    let one = app.seed_pair_wanting(1.0, 2.0, 4).await;
    let two = app.seed_pair_wanting(3.0, 4.0, 4).await;
    let mut trainers = Vec::new();
    for name in ["a", "b", "c", "d"] {
        let hash = format!("{name}-hash");
        trainers.push(
            store
                .create_trainer(name, Role::Trainer, &hash)
                .await
                .unwrap(),
        );
    }
    let (a, b, c, d) = (trainers[0], trainers[1], trainers[2], trainers[3]);
    // A gold pair counts for gold accuracy, not agreement (everyone labels it).
    let gold = app.seed_pair_wanting(5.0, 6.0, 4).await;
    store.set_task_gold(gold, Some(Right)).await.unwrap();
    for (task, trainer, choice, response_ms) in [
        (gold, a, Right, None),
        (gold, b, Right, None),
        (gold, c, Left, None),
        (one, a, Left, Some(300)),
        (one, b, Left, None),
        (one, c, Right, Some(500)),
        (two, a, Right, Some(100)),
        (two, b, CantTell, Some(40)),
        (two, c, Right, Some(200)),
        (two, d, CantTell, None),
    ] {
        store
            .insert_label(&NewLabel {
                task,
                trainer,
                choice,
                response_ms,
                idempotency_key: None,
                playback: Default::default(),
            })
            .await
            .unwrap();
    }
    let stats = store.trainer_stats(ExperimentId(1)).await.unwrap();
    let stats_of = |t| stats.iter().find(|s| s.trainer_id == t).unwrap();
    let of = |t| (stats_of(t).agreement_pairs, stats_of(t).agreement_same);
    // a: b agrees and c not on one, c agrees on two (b's "can't tell" is no answer).
    assert_eq!(of(a), (3, 2));
    // b: a agrees and c not on one; its "can't tell" on two is compared with no one.
    assert_eq!(of(b), (2, 1));
    // c: a and b disagree on one, a agrees on two.
    assert_eq!(of(c), (3, 1));
    // d said only "can't tell": no agreement to show.
    assert_eq!(of(d), (0, 0));
    assert_eq!(stats_of(d).agreement(), None);
    // The median response time of the times given: the mean of the middle two of an
    // even count (a: 100 and 300; c: 200 and 500).
    let median = |t| stats_of(t).median_response_ms;
    assert_eq!(
        [median(a), median(b), median(c), median(d)],
        [Some(200), Some(40), Some(350), None]
    );
    let gold_of = |stats: &[clicker::store::TrainerStats], t| {
        let s = stats.iter().find(|s| s.trainer_id == t).unwrap();
        (s.gold_answered, s.gold_correct)
    };
    assert_eq!(
        [gold_of(&stats, a), gold_of(&stats, b), gold_of(&stats, c)],
        [(1, 1), (1, 1), (1, 0)]
    );
    // Gold accuracy (and the auto-pause reading it) is judged by the gold answer a label
    // was given against, as the exports give it: changing a pair's gold, or making an
    // answered pair gold, rewrites no one's record.
    store.set_task_gold(gold, Some(Left)).await.unwrap();
    store.set_task_gold(one, Some(Right)).await.unwrap();
    let stats = store.trainer_stats(ExperimentId(1)).await.unwrap();
    assert_eq!(
        [gold_of(&stats, a), gold_of(&stats, b), gold_of(&stats, c)],
        [(1, 1), (1, 1), (1, 0)]
    );
    assert_eq!(store.gold_record(c, ExperimentId(1)).await.unwrap(), (1, 0));
    let records = store.gold_records(ExperimentId(1)).await.unwrap();
    assert_eq!(records.get(&a), Some(&(1, 1)));
}

#[tokio::test]
async fn anonymous_visitors_who_did_nothing_for_a_day_are_forgotten_and_everyone_else_kept() {
    let app = TestApp::spawn().await;
    let id = experiment(&app, "open study", ExperimentConfig::default()).await;
    queue_pairs(&app, id, 2, 1).await;
    let page = format!("/label?experiment={id}");
    // A drive-by visit, a visitor who answers a pair, one who only holds a task, an invited
    // visitor who does nothing, and a trainer the admin made.
    let mut drive_by = Browser::new(&app);
    drive_by.get(&page).await;
    let idle = drive_by.me().await["id"].as_i64().expect("an id");
    let mut worker = Browser::new(&app);
    worker.get(&page).await;
    let task: Value = worker.get("/api/v1/tasks/next").await.json().await.unwrap();
    let answered = worker
        .post_json(
            &format!("/api/v1/tasks/{}/label", task["id"]),
            &json!({"choice": "left"}),
        )
        .await;
    assert_eq!(answered.status(), StatusCode::CREATED);
    let mut holder = Browser::new(&app);
    holder.get(&page).await;
    let held: Value = holder.get("/api/v1/tasks/next").await.json().await.unwrap();
    assert!(held["id"].is_i64(), "{held}");
    let mut invited = Browser::new(&app);
    invited.get(&invite(&app, id, None).await).await;
    let made = app
        .post_json(
            "/api/v1/trainers",
            Some(ADMIN_TOKEN),
            &json!({"display_name": "anonymous trainer"}),
        )
        .await;
    assert_eq!(made.status(), StatusCode::CREATED);
    let joined = app.store().trainer_stats(id).await.unwrap().len();
    assert_eq!(joined, 4, "four visitors joined the study");

    let now = clicker::store::now_ms();
    assert_eq!(
        app.store()
            .forget_idle_visitors(now - 86_400_000, 1000)
            .await
            .unwrap(),
        0,
        "nobody is forgotten on their first day"
    );
    assert_eq!(
        app.store()
            .forget_idle_visitors(now + 1, 1000)
            .await
            .unwrap(),
        1,
        "only the drive-by visit is forgotten"
    );
    let ids: Vec<i64> = app
        .store()
        .list_trainers()
        .await
        .unwrap()
        .iter()
        .map(|t| t.id.0)
        .collect();
    assert!(!ids.contains(&idle), "{ids:?}");
    assert_eq!(
        ids.len(),
        4,
        "worker, holder, invited and the admin-made trainer"
    );
    assert_eq!(app.store().trainer_stats(id).await.unwrap().len(), 3);
    // The forgotten visitor's cookie no longer signs them in; coming back makes them anew.
    assert_eq!(
        drive_by.get("/api/v1/me").await.status(),
        StatusCode::UNAUTHORIZED
    );
    drive_by.get(&page).await;
    let again = drive_by.me().await["id"].as_i64().expect("an id");
    assert_ne!(again, idle);
    assert_eq!(
        worker.get("/api/v1/me").await.status(),
        StatusCode::OK,
        "a visitor who worked keeps their identity"
    );
}

#[tokio::test]
async fn a_used_up_link_lets_back_in_whoever_joined_through_it_still_paused_if_paused() {
    let app = TestApp::spawn().await;
    let id = experiment(&app, "one seat", ExperimentConfig::default()).await;
    queue_pairs(&app, id, 2, 1).await;
    let link = invite(&app, id, Some(1)).await;
    let with_pid = format!("{link}?PROLIFIC_PID=aaaa1111bbbb2222cccc3333");
    let mut laptop = Browser::new(&app);
    assert_eq!(laptop.get(&with_pid).await.status(), StatusCode::SEE_OTHER);
    let trainer = laptop.me().await["id"].as_i64().unwrap();

    // The same participant again, on this browser and on another device: let in.
    assert_eq!(laptop.get(&link).await.status(), StatusCode::SEE_OTHER);
    let mut phone = Browser::new(&app);
    let back = phone.get(&with_pid).await;
    assert_eq!(back.status(), StatusCode::SEE_OTHER);
    assert_eq!(location(&back), format!("/label?experiment={id}&joined=1"));
    assert_eq!(phone.me().await["id"].as_i64(), Some(trainer));
    // Anyone else: the link is used up.
    let mut stranger = Browser::new(&app);
    let other = stranger
        .get(&format!("{link}?PROLIFIC_PID=dddd4444eeee5555ffff6666"))
        .await;
    assert_eq!(other.status(), StatusCode::GONE);
    assert_eq!(
        Browser::new(&app).get(&link).await.status(),
        StatusCode::GONE
    );
    assert_eq!(app.store().list_invites(id).await.unwrap()[0].uses, 1);

    // Paused, the participant coming back on a new device is the same trainer, still paused.
    let paused = app
        .post_json(
            &format!("/api/v1/trainers/{trainer}/pause"),
            Some(ADMIN_TOKEN),
            &json!({}),
        )
        .await;
    assert_eq!(paused.status(), StatusCode::OK);
    let mut tablet = Browser::new(&app);
    assert_eq!(tablet.get(&with_pid).await.status(), StatusCode::SEE_OTHER);
    assert_eq!(tablet.me().await["id"].as_i64(), Some(trainer));
    let next = tablet
        .get(&format!("/api/v1/tasks/next?experiment={id}"))
        .await;
    assert_eq!(next.status(), StatusCode::FORBIDDEN, "still paused");
}

#[tokio::test]
async fn a_trainer_in_no_experiment_is_handed_no_task_of_a_study() {
    let app = TestApp::spawn().await;
    let study = experiment(
        &app,
        "study",
        ExperimentConfig {
            instructions: "Read this first.".into(),
            quota: Some(5),
            ..Default::default()
        },
    )
    .await;
    queue_pairs(&app, study, 2, 1).await;
    let token = app.new_trainer("api trainer").await;
    // Only the study has tasks: nothing for a trainer who did not join it.
    let none = app.get("/api/v1/tasks/next", Some(&token)).await;
    assert_eq!(none.status(), StatusCode::NO_CONTENT);
    let open = app.seed_pair(1.0, 2.0).await;
    let task: Value = app.get_json("/api/v1/tasks/next", Some(&token)).await;
    assert_eq!(
        task["id"].as_i64(),
        Some(open.0),
        "the default experiment's"
    );
    // Named, the study's tasks come (an API trainer is not held to its instructions).
    let named: Value = app
        .get_json(
            &format!("/api/v1/tasks/next?experiment={study}"),
            Some(&token),
        )
        .await;
    assert_eq!(named["experiment_id"].as_i64(), Some(study.0), "{named}");
}

#[tokio::test]
async fn a_finished_experiment_hands_out_none_of_its_queued_pairs_but_takes_the_answers_in_hand() {
    let app = TestApp::spawn().await;
    let config = ExperimentConfig {
        total_labels: None,
        ..Default::default()
    };
    let id = experiment(&app, "done early", config).await;
    let tasks = queue_pairs(&app, id, 3, 1).await;
    let next = format!("/api/v1/tasks/next?experiment={}", id.0);
    let holder = app.new_trainer("holder").await;
    let held: Value = app.get(&next, Some(&holder)).await.json().await.unwrap();
    // PPO's budget is spent (with no label budget, the worker finishes there).
    app.store()
        .set_experiment_status(id, clicker::store::ExperimentStatus::Finished, None)
        .await
        .expect("finished");
    let late = app.new_trainer("late").await;
    let refused = app.get(&next, Some(&late)).await;
    assert_eq!(refused.status(), StatusCode::CONFLICT);
    assert!(error_message(refused).await.contains("is finished"));
    // Naming a queued task without a lease is refused too, with the same code.
    let other = tasks
        .iter()
        .find(|t| Some(t.0) != held["id"].as_i64())
        .expect("another task");
    let unleased = app
        .post_json(
            &format!("/api/v1/tasks/{}/label", other.0),
            Some(&late),
            &json!({"choice": "left"}),
        )
        .await;
    assert_eq!(unleased.status(), StatusCode::CONFLICT);
    error_message(unleased).await;
    // The trainer who held a pair when it finished may still answer it: nothing they did
    // is thrown away.
    let answered = app
        .post_json(
            &format!("/api/v1/tasks/{}/label", held["id"]),
            Some(&holder),
            &json!({"choice": "left"}),
        )
        .await;
    assert_eq!(answered.status(), StatusCode::CREATED);
    assert_eq!(app.store().label_ids(id).await.unwrap().len(), 1);
}

/// Answers `n` pairs as `browser`'s trainer; the last answer's body.
async fn answer_pairs(browser: &mut Browser, experiment: ExperimentId, n: usize) -> Value {
    let mut last = Value::Null;
    for _ in 0..n {
        let task: Value = browser
            .get(&format!("/api/v1/tasks/next?experiment={experiment}"))
            .await
            .json()
            .await
            .expect("a task");
        let response = browser
            .post_json(
                &format!("/api/v1/tasks/{}/label", task["id"]),
                &json!({"choice": "left"}),
            )
            .await;
        assert_eq!(response.status(), StatusCode::CREATED);
        last = response.json().await.expect("JSON");
    }
    last
}

/// A study asking `quota` pairs for `code`, four pairs queued, and a Prolific participant
/// `pid` who joined and answered one.
async fn study_with_one_answer(
    app: &TestApp,
    quota: usize,
    code: &str,
    pid: &str,
) -> (ExperimentId, Browser) {
    let config = ExperimentConfig {
        quota: Some(quota),
        completion_code: Some(code.into()),
        ..Default::default()
    };
    let id = experiment(app, "study", config).await;
    queue_pairs(app, id, 4, 1).await;
    let mut browser = Browser::new(app);
    browser
        .get(&format!(
            "{}?PROLIFIC_PID={pid}",
            invite(app, id, None).await
        ))
        .await;
    answer_pairs(&mut browser, id, 1).await;
    (id, browser)
}

/// One "good" press (id `id`) on frame 1 of `clip` as `browser`'s trainer, three frames
/// watched; asserts it is stored.
async fn press_once(browser: &mut Browser, clip: clicker::domain::WatchClipId, id: &str) {
    let pressed = browser
        .post_json(
            &format!("/api/v1/watch/{clip}/presses"),
            &json!({
                "presses": [{"id": id, "frame": 1, "word": "good", "display_fps": 2.0}],
                "frames_watched": 3
            }),
        )
        .await;
    assert!(pressed.status().is_success(), "{:?}", pressed.text().await);
}

async fn page(browser: &mut Browser, path: &str) -> (StatusCode, String) {
    let response = browser.get(path).await;
    (response.status(), response.text().await.expect("text"))
}

#[tokio::test]
async fn an_mturk_preview_without_a_worker_id_counts_no_use_of_a_single_use_link() {
    // MTurk previews a HIT with assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE and no workerId.
    let app = TestApp::spawn().await;
    let id = experiment(&app, "hit", ExperimentConfig::default()).await;
    let single = invite(&app, id, Some(1)).await;
    let mut browser = Browser::new(&app);
    let (status, text) = page(
        &mut browser,
        &format!("{single}?assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE&hitId=H1"),
    )
    .await;
    assert_eq!(status, StatusCode::OK);
    assert!(text.contains("Accept the HIT"), "{text}");
    assert!(browser.cookie.is_none(), "a preview got a session");
    assert!(app.store().trainer_stats(id).await.unwrap().is_empty());
    assert_eq!(app.store().list_invites(id).await.unwrap()[0].uses, 0);
    // The worker who accepts, in the same browser, gets in with the link's one use.
    let accepted = browser
        .get(&format!("{single}?workerId=W1&assignmentId=A1&hitId=H1"))
        .await;
    assert_eq!(accepted.status(), StatusCode::SEE_OTHER);
    let stats = app.store().trainer_stats(id).await.unwrap();
    assert_eq!(stats.len(), 1);
    assert_eq!(stats[0].external_id.as_deref(), Some("W1"));
    assert_eq!(stats[0].session_id.as_deref(), Some("A1"));
}

#[tokio::test]
async fn a_join_link_that_cannot_name_its_participant_is_a_bad_link_not_an_anonymous_one() {
    let app = TestApp::spawn().await;
    let id = experiment(&app, "study", ExperimentConfig::default()).await;
    let link = invite(&app, id, None).await;
    for (query, says) in [
        // Prolific's placeholder left unfilled: the study and session ids alone.
        ("PROLIFIC_PID=&STUDY_ID=s1&SESSION_ID=x1", "no PROLIFIC_PID"),
        ("STUDY_ID=s1&SESSION_ID=x1", "no PROLIFIC_PID"),
        ("PROLIFIC_PID=abc&PROLIFIC_PID=def", "twice"),
        ("hitId=H1&assignmentId=A1", "no workerId"),
    ] {
        let mut browser = Browser::new(&app);
        let (status, text) = page(&mut browser, &format!("{link}?{query}")).await;
        assert_eq!(status, StatusCode::BAD_REQUEST, "{query}");
        assert!(
            text.contains("Bad link") && text.contains(says),
            "{query}: {text}"
        );
        assert!(browser.cookie.is_none(), "{query} got a session");
    }
    assert!(app.store().trainer_stats(id).await.unwrap().is_empty());
    // Keys in another case are read as the platform's, ids and all.
    let mut browser = Browser::new(&app);
    let joined = browser
        .get(&format!(
            "{link}?prolific_pid=abc123&study_id=s1&session_id=x1"
        ))
        .await;
    assert_eq!(joined.status(), StatusCode::SEE_OTHER);
    let stats = app.store().trainer_stats(id).await.unwrap();
    assert_eq!(stats[0].platform.as_deref(), Some("prolific"));
    assert_eq!(stats[0].external_id.as_deref(), Some("abc123"));
    assert_eq!(
        (stats[0].study_id.as_deref(), stats[0].session_id.as_deref()),
        (Some("s1"), Some("x1"))
    );
    // Another recruiter's keys (CloudResearch's assignmentId with its participantId) are
    // not MTurk's: no refusal.
    let mut other = Browser::new(&app);
    let connect = other
        .get(&format!(
            "{link}?assignmentId=A1&participantId=P1&projectId=X"
        ))
        .await;
    assert_eq!(connect.status(), StatusCode::SEE_OTHER);
    // The same value twice is one value.
    let mut again = Browser::new(&app);
    let twice = again
        .get(&format!("{link}?PROLIFIC_PID=abc123&PROLIFIC_PID=abc123"))
        .await;
    assert_eq!(twice.status(), StatusCode::SEE_OTHER);
}

#[tokio::test]
async fn a_completion_stands_when_the_quota_is_raised_and_the_study_closing_on_a_participant_completes_them(
) {
    let app = TestApp::spawn().await;
    let config = ExperimentConfig {
        quota: Some(2),
        completion_code: Some("CODE77".into()),
        total_labels: Some(5),
        ..Default::default()
    };
    let id = experiment(&app, "study", config).await;
    queue_pairs(&app, id, 8, 2).await;
    let link = invite(&app, id, None).await;
    let mut first = Browser::new(&app);
    first.get(&format!("{link}?PROLIFIC_PID=first1")).await;
    let done = answer_pairs(&mut first, id, 2).await;
    assert_eq!(done["progress"]["completed"], true);

    // Raising the quota asks for more, but the code the participant earned stays on /done.
    let raised = app
        .patch_json(&format!("/api/v1/experiments/{id}"), &json!({"quota": 3}))
        .await;
    assert_eq!(raised.status(), StatusCode::OK);
    let (_, text) = page(&mut first, &format!("/done?experiment={id}")).await;
    assert!(text.contains("CODE77"), "the code was taken back: {text}");
    assert!(text.contains("your code stands"), "{text}");
    assert!(text.contains("(optional)"), "{text}");

    // A second participant is mid-way when a third fills the study's five labels.
    let mut second = Browser::new(&app);
    second.get(&format!("{link}?PROLIFIC_PID=second2")).await;
    answer_pairs(&mut second, id, 1).await;
    let mut late = Browser::new(&app);
    late.get(&format!("{link}?PROLIFIC_PID=late3")).await;
    let mut third = Browser::new(&app);
    third.get(&format!("{link}?PROLIFIC_PID=third3")).await;
    answer_pairs(&mut third, id, 2).await;
    assert_eq!(app.store().count_labels(id).await.unwrap(), 5);
    let next = second
        .get(&format!("/api/v1/tasks/next?experiment={id}"))
        .await;
    assert_eq!(next.status(), StatusCode::CONFLICT, "the study is full");
    // The study stopped them, not they it: their one answer earns the code.
    let (_, text) = page(&mut second, &format!("/done?experiment={id}")).await;
    assert!(text.contains("CODE77"), "{text}");
    assert!(text.contains("all the answers it needs"), "{text}");
    assert!(!text.contains("Compare"), "{text}");
    // Someone who had not begun is told to return the study, with no code.
    let (_, text) = page(&mut late, &format!("/done?experiment={id}")).await;
    assert!(!text.contains("CODE77"), "{text}");
    assert!(
        text.contains("Nothing left to do") && text.contains("return the study"),
        "{text}"
    );

    // The researcher can tell the two kinds of completion apart.
    let table = app
        .get_json(
            &format!("/api/v1/experiments/{id}/trainers"),
            Some(ADMIN_TOKEN),
        )
        .await;
    let by = |pid: &str| {
        table["trainers"]
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["external_id"] == pid)
            .map(|t| t["completed_by"].clone())
            .unwrap_or_else(|| panic!("{pid} in {table}"))
    };
    assert_eq!(by("first1"), "quota");
    assert_eq!(by("second2"), "study_closed");
    assert_eq!(by("late3"), Value::Null);
    // And so does the dashboard's trainers table.
    let admin = app.admin_session().await;
    let live = app
        .page_text(
            &format!("/admin/experiments/{id}/live"),
            Some(&admin.cookie),
        )
        .await;
    assert_eq!(live.matches("(study closed)").count(), 1, "{live}");
    // first1 met the quota, second2 was completed by the study's end; third3 (2 of the
    // raised 3, not back on /done yet) and late3 are not, and the page says why.
    assert!(
        live.contains(
            "<strong>1</strong> completed, <strong>1</strong> completed by the study's end"
        ) && live.contains("<strong>0</strong> paused, <strong>2</strong> not completed: the study takes no more work"),
        "{live}"
    );
}

#[tokio::test]
async fn a_failed_study_completes_nobody_and_a_study_of_presses_closes_on_its_presses() {
    let app = TestApp::spawn().await;
    let (id, mut browser) = study_with_one_answer(&app, 3, "CODE55", "failing1").await;
    app.store()
        .set_experiment_status(id, clicker::store::ExperimentStatus::Failed, None)
        .await
        .unwrap();
    // A worker's failure may be resumed from: the participant waits, and is not completed.
    let (_, text) = page(&mut browser, &format!("/done?experiment={id}")).await;
    assert!(
        text.contains("Not finished yet") && !text.contains("CODE55"),
        "{text}"
    );
    // A screen reader reads the title first: not "Thank you".
    assert!(
        text.contains("<title>Not finished yet — Clicker</title>"),
        "{text}"
    );
    assert!(app.store().trainer_stats(id).await.unwrap()[0]
        .completed_at
        .is_none());

    // Presses alone: `total_labels` counts presses, and once they are in the study is closed.
    let presses = app
        .experiment_configured(
            "presses",
            ExperimentConfig {
                feedback: clicker::config::FeedbackMode::Evaluative,
                total_labels: Some(1),
                watch_quota_seconds: Some(60.0),
                completion_code: Some("CODE66".into()),
                ..Default::default()
            },
        )
        .await;
    let (clip, _) = app.seed_watch_clip(presses, 3, 2.0).await;
    let mut watcher = Browser::new(&app);
    watcher
        .get(&format!(
            "{}?PROLIFIC_PID=watcher1",
            invite(&app, presses, None).await
        ))
        .await;
    press_once(&mut watcher, clip, "p1").await;
    let next = watcher
        .get(&format!("/api/v1/watch/next?experiment={presses}"))
        .await;
    assert_eq!(next.status(), StatusCode::CONFLICT);
    let (_, text) = page(&mut watcher, &format!("/done?experiment={presses}")).await;
    assert!(
        text.contains("CODE66") && text.contains("all the answers it needs"),
        "{text}"
    );
    // A visitor the study did not recruit (no invite: they opened its page) is thanked for
    // their presses, not paid for the study's end.
    let mut stranger = Browser::new(&app);
    stranger.get(&format!("/watch?experiment={presses}")).await;
    press_once(&mut stranger, clip, "s1").await;
    let (_, text) = page(&mut stranger, &format!("/done?experiment={presses}")).await;
    assert!(
        !text.contains("CODE66") && text.contains("Thank you for your answers"),
        "{text}"
    );
    // No trainer floods a clip: at most four presses per frame of it.
    let flood: Vec<Value> = (0..500)
        .map(|i| json!({"id": format!("f{i}"), "frame": 0, "word": "good", "display_fps": 2.0}))
        .collect();
    let refused = watcher
        .post_json(
            &format!("/api/v1/watch/{clip}/presses"),
            &json!({ "presses": flood }),
        )
        .await;
    assert_eq!(refused.status(), StatusCode::UNPROCESSABLE_ENTITY);
    assert!(refused.text().await.unwrap().contains("per frame"));
}

#[tokio::test]
async fn a_paused_participant_is_told_no_more_tasks_come_not_to_compare_more() {
    let app = TestApp::spawn().await;
    let (id, mut browser) = study_with_one_answer(&app, 4, "CODE88", "paused1").await;
    let trainer = browser.me().await["id"].as_i64().unwrap();
    let paused = app
        .post_json(
            &format!("/api/v1/trainers/{trainer}/pause"),
            Some(ADMIN_TOKEN),
            &json!({"reason": "bad answers"}),
        )
        .await;
    assert_eq!(paused.status(), StatusCode::OK);
    let (_, text) = page(&mut browser, &format!("/done?experiment={id}")).await;
    assert!(text.contains("No more tasks for you"), "{text}");
    assert!(text.contains("message the researcher"), "{text}");
    assert!(
        !text.contains("Compare") && !text.contains("CODE88"),
        "{text}"
    );
}

#[tokio::test]
async fn a_later_visit_keeps_its_session_id_and_a_second_mturk_assignment_is_not_completed_for_free(
) {
    let app = TestApp::spawn().await;
    let config = ExperimentConfig {
        quota: Some(1),
        completion_code: Some("CODE99".into()),
        ..Default::default()
    };
    let id = experiment(&app, "study", config).await;
    queue_pairs(&app, id, 4, 2).await;
    let link = invite(&app, id, None).await;
    // Prolific: the same participant on a second device, with a new session.
    let mut laptop = Browser::new(&app);
    laptop
        .get(&format!(
            "{link}?PROLIFIC_PID=pp1&STUDY_ID=s1&SESSION_ID=sess1"
        ))
        .await;
    let mut phone = Browser::new(&app);
    let back = phone
        .get(&format!(
            "{link}?PROLIFIC_PID=pp1&STUDY_ID=s1&SESSION_ID=sess2"
        ))
        .await;
    assert_eq!(back.status(), StatusCode::SEE_OTHER);
    // Again with the same session: kept once.
    Browser::new(&app)
        .get(&format!(
            "{link}?PROLIFIC_PID=pp1&STUDY_ID=s1&SESSION_ID=sess2"
        ))
        .await;
    // MTurk: a worker completes one assignment, then opens the link from a second HIT.
    let mut worker = Browser::new(&app);
    worker
        .get(&format!("{link}?workerId=W9&hitId=H1&assignmentId=ASG1"))
        .await;
    answer_pairs(&mut worker, id, 1).await;
    let (status, text) = page(
        &mut worker,
        &format!("{link}?workerId=W9&hitId=H2&assignmentId=ASG2"),
    )
    .await;
    assert_eq!(status, StatusCode::CONFLICT);
    assert!(
        text.contains("already completed") && text.contains("ASG1"),
        "{text}"
    );
    assert!(!text.contains("CODE99"), "{text}");
    // The same assignment again (copying the code) is let in.
    let same = worker
        .get(&format!("{link}?workerId=W9&hitId=H1&assignmentId=ASG1"))
        .await;
    assert_eq!(same.status(), StatusCode::SEE_OTHER);

    let stats = app.store().trainer_stats(id).await.unwrap();
    let of = |pid: &str| {
        stats
            .iter()
            .find(|t| t.external_id.as_deref() == Some(pid))
            .unwrap()
    };
    assert_eq!(of("pp1").session_id.as_deref(), Some("sess1"));
    assert_eq!(of("pp1").later_session_ids, vec!["sess2".to_string()]);
    assert_eq!(of("W9").session_id.as_deref(), Some("ASG1"));
    // The refused assignment is not kept: nothing in it is to be paid.
    assert!(of("W9").later_session_ids.is_empty());

    // A link opened again and again keeps the first 50 later sessions, not all of them.
    let pp1 = of("pp1").trainer_id;
    for i in 0..60 {
        app.store()
            .record_visit(pp1, id, Some("s1"), &format!("again{i}"))
            .await
            .unwrap();
    }
    let stats = app.store().trainer_stats(id).await.unwrap();
    let kept = &stats
        .iter()
        .find(|t| t.trainer_id == pp1)
        .unwrap()
        .later_session_ids;
    assert_eq!(kept.len() as i64, clicker::store::MAX_LATER_VISITS);
    assert_eq!(kept[0], "sess2");
}

#[tokio::test]
async fn a_browser_that_sends_no_cookie_back_after_joining_is_told_to_allow_cookies() {
    let app = TestApp::spawn().await;
    let id = experiment(&app, "study", ExperimentConfig::default()).await;
    let mut browser = Browser::new(&app);
    let joined = browser
        .get(&format!(
            "{}?PROLIFIC_PID=nocookie1",
            invite(&app, id, None).await
        ))
        .await;
    let next = location(&joined);
    assert_eq!(next, format!("/label?experiment={id}&joined=1"));
    let before = app.store().trainer_stats(id).await.unwrap().len();
    // Cookies blocked: the browser comes back without the one just set.
    let mut blocked = Browser::new(&app);
    let (status, text) = page(&mut blocked, &next).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert!(text.contains("Cookies needed"), "{text}");
    assert!(blocked.cookie.is_none());
    assert_eq!(app.store().trainer_stats(id).await.unwrap().len(), before);
    // With its cookie, the same address is the study's page.
    let (status, _) = page(&mut browser, &next).await;
    assert_eq!(status, StatusCode::OK);
}

#[tokio::test]
async fn two_tabs_of_one_trainer_are_handed_different_pairs_and_a_reload_its_own() {
    let app = TestApp::spawn().await;
    let id = experiment(&app, "tabs", ExperimentConfig::default()).await;
    queue_pairs(&app, id, 4, 2).await;
    let token = app.new_trainer("two tabs").await;
    let next = |tab: Option<&str>| {
        let path = match tab {
            Some(tab) => format!("/api/v1/tasks/next?experiment={id}&tab={tab}"),
            None => format!("/api/v1/tasks/next?experiment={id}"),
        };
        let (app, token) = (&app, token.clone());
        async move {
            let task: Value = app.get_json(&path, Some(&token)).await;
            task["id"].as_i64().expect("a task")
        }
    };
    let first = next(Some("tab-a")).await;
    let second = next(Some("tab-b")).await;
    assert_ne!(
        first, second,
        "the second tab was handed the first tab's pair"
    );
    // A reload is the same tab: its pair comes back.
    assert_eq!(next(Some("tab-a")).await, first);
    assert_eq!(next(Some("tab-b")).await, second);
    // The second tab answers its own pair; the first's is still its own.
    let answered = app
        .post_json(
            &format!("/api/v1/tasks/{second}/label"),
            Some(&token),
            &json!({"choice": "left"}),
        )
        .await;
    assert_eq!(answered.status(), StatusCode::CREATED);
    let third = next(Some("tab-b")).await;
    assert!(![first, second].contains(&third), "{third}");
    // A client naming no tab gets back what the trainer holds, as before.
    assert!([first, third].contains(&next(None).await));
    for bad in ["a%20b", &"x".repeat(65)] {
        let refused = app
            .get(
                &format!("/api/v1/tasks/next?experiment={id}&tab={bad}"),
                Some(&token),
            )
            .await;
        assert_eq!(refused.status(), StatusCode::BAD_REQUEST, "{bad}");
    }
}

#[tokio::test]
async fn one_trainer_holds_at_most_four_pairs_so_the_rest_stay_for_others() {
    let app = TestApp::spawn().await;
    let id = experiment(&app, "hoard", ExperimentConfig::default()).await;
    queue_pairs(&app, id, 6, 1).await;
    // Asks for a pair as `token`, excluding `held`, and adds it to them.
    let lease = |token: String, held: Vec<i64>| {
        let app = &app;
        async move {
            let exclude: Vec<String> = held.iter().map(i64::to_string).collect();
            let path = format!(
                "/api/v1/tasks/next?experiment={id}&exclude={}",
                exclude.join(",")
            );
            let task: Value = app.get_json(&path, Some(&token)).await;
            let mut held = held;
            held.push(task["id"].as_i64().expect("a task"));
            held
        }
    };
    let hoarder = app.new_trainer("hoarder").await;
    let mut held = Vec::new();
    for _ in 0..6 {
        held = lease(hoarder.clone(), held).await;
    }
    // Asking for all six leased each in turn, but the oldest two were given back.
    let other = app.new_trainer("other").await;
    let mut theirs = Vec::new();
    for _ in 0..2 {
        theirs = lease(other.clone(), theirs).await;
    }
    assert_eq!(
        theirs.iter().collect::<HashSet<_>>(),
        held[..2].iter().collect::<HashSet<_>>()
    );
    // The hoarder's latest four are still theirs: a third trainer finds nothing.
    let third = app.new_trainer("third").await;
    let none = app
        .get(&format!("/api/v1/tasks/next?experiment={id}"), Some(&third))
        .await;
    assert_eq!(none.status(), StatusCode::NO_CONTENT);
}

/// A gold pair the worker made (born gold, with no redundancy of its own to give back),
/// withdrawn and then made plain, stays withdrawn: it was handed out again and labelled.
#[tokio::test]
async fn a_withdrawn_gold_pair_the_worker_made_stays_withdrawn_when_made_plain() {
    let app = TestApp::spawn().await;
    let left = app.seed_segment(ExperimentId(1), 10.0).await;
    let right = app.seed_segment(ExperimentId(1), 90.0).await;
    let task = app
        .store()
        .insert_gold_task(ExperimentId(1), left, right, clicker::domain::Choice::Right)
        .await
        .expect("gold task");
    let withdrawn = app
        .post_json(
            &format!("/api/v1/tasks/{task}/withdraw"),
            Some(ADMIN_TOKEN),
            &json!({}),
        )
        .await;
    assert_eq!(withdrawn.status(), StatusCode::OK);
    let plain = app
        .post_json(
            &format!("/api/v1/tasks/{task}/gold"),
            Some(ADMIN_TOKEN),
            &json!({"answer": null}),
        )
        .await;
    assert_eq!(plain.status(), StatusCode::OK);
    let trainer = app.new_trainer("after").await;
    let next = app
        .get("/api/v1/tasks/next?experiment=1", Some(&trainer))
        .await;
    assert_eq!(
        next.status(),
        StatusCode::NO_CONTENT,
        "the withdrawn pair was handed out: {:?}",
        next.text().await
    );
}
