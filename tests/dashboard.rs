//! The admin dashboard over real HTTP: sign-in, who may see it, CSRF, the forms and the plots.

mod common;

use clicker::domain::{ExperimentId, TrainerId};
use clicker::http::hash_token;
use clicker::store::{ExperimentStatus, TrainerStatus};
use common::{eventually, TestApp, ADMIN_TOKEN};
use reqwest::StatusCode;
use serde_json::{json, Value};

fn location(response: &reqwest::Response) -> String {
    response
        .headers()
        .get("location")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string()
}

async fn status_of(app: &TestApp, id: i64) -> ExperimentStatus {
    app.store()
        .experiment(ExperimentId(id))
        .await
        .unwrap()
        .expect("experiment")
        .status
}

/// A trainer who labelled one pair of experiment 1; returns their id.
async fn trainer_with_a_label(app: &TestApp) -> (TrainerId, String) {
    let token = app.new_trainer("Ada").await;
    let task = app.seed_pair(1.0, 5.0).await;
    let next = app.get("/api/v1/tasks/next", Some(&token)).await;
    assert_eq!(next.status(), StatusCode::OK);
    let response = app
        .post_json(
            &format!("/api/v1/tasks/{}/label", task.0),
            Some(&token),
            &json!({"choice": "right", "response_ms": 1500}),
        )
        .await;
    assert_eq!(response.status(), StatusCode::CREATED);
    let me: Value = app.get_json("/api/v1/me", Some(&token)).await;
    (TrainerId(me["id"].as_i64().unwrap()), token)
}

#[tokio::test]
async fn signing_in_sets_an_http_only_strict_cookie_scoped_to_admin() {
    let app = TestApp::spawn().await;
    let response = app
        .post_form("/admin/login", None, &[("token", ADMIN_TOKEN)])
        .await;
    assert_eq!(response.status(), StatusCode::SEE_OTHER);
    assert_eq!(location(&response), "/admin");
    let cookie = response
        .headers()
        .get("set-cookie")
        .unwrap()
        .to_str()
        .unwrap()
        .to_string();
    assert!(cookie.starts_with("clicker_admin="), "{cookie}");
    for part in [
        "HttpOnly",
        "SameSite=Strict",
        "Path=/admin",
        "Max-Age=43200",
    ] {
        assert!(cookie.contains(part), "{part} missing from {cookie}");
    }
    assert!(!cookie.contains("Secure"), "{cookie}");
    let session = cookie.split(';').next().unwrap();
    let page = app.get_page("/admin", Some(session)).await;
    assert_eq!(page.status(), StatusCode::OK);
    let body = page.text().await.unwrap();
    assert!(body.contains("Experiments"), "{body}");
    assert!(body.contains("/admin/experiments/1"), "{body}");
}

#[tokio::test]
async fn a_wrong_token_gets_the_sign_in_page_again_with_401() {
    let app = TestApp::spawn().await;
    let response = app
        .post_form("/admin/login", None, &[("token", "not-the-token")])
        .await;
    assert_eq!(response.status(), StatusCode::UNAUTHORIZED);
    assert!(response.headers().get("set-cookie").is_none());
    let body = response.text().await.unwrap();
    assert!(body.contains("not the admin token"), "{body}");
    assert!(body.contains("name=\"token\""), "{body}");
}

#[tokio::test]
async fn pages_without_a_cookie_redirect_to_the_sign_in_page() {
    let app = TestApp::spawn().await;
    for path in [
        "/admin",
        "/admin/experiments/1",
        "/admin/experiments/1/export.csv",
    ] {
        let response = app.get_page(path, None).await;
        assert_eq!(response.status(), StatusCode::SEE_OTHER, "{path}");
        assert_eq!(location(&response), "/admin/login", "{path}");
    }
    let stale = app.get_page("/admin", Some("clicker_admin=deadbeef")).await;
    assert_eq!(stale.status(), StatusCode::SEE_OTHER);
    let response = app.post_form("/admin/experiments/1/pause", None, &[]).await;
    assert_eq!(response.status(), StatusCode::SEE_OTHER);
    assert_eq!(status_of(&app, 1).await, ExperimentStatus::Running);
    let login = app.get_page("/admin/login", None).await;
    assert_eq!(login.status(), StatusCode::OK);
}

#[tokio::test]
async fn a_trainers_credentials_do_not_open_the_dashboard() {
    let app = TestApp::spawn().await;
    let trainer = app.new_trainer("t").await;
    // A bearer token of a trainer: an HTML 403.
    let response = app.get("/admin", Some(&trainer)).await;
    assert_eq!(response.status(), StatusCode::FORBIDDEN);
    let content_type = response.headers()["content-type"]
        .to_str()
        .unwrap()
        .to_string();
    assert!(content_type.starts_with("text/html"), "{content_type}");
    // A trainer's token in the admin cookie: 403 as well.
    let cookie = format!("clicker_admin={trainer}");
    let response = app.get_page("/admin/experiments/1", Some(&cookie)).await;
    assert_eq!(response.status(), StatusCode::FORBIDDEN);
    // A trainer's own session cookie is not an admin session: sign in first.
    let cookie = format!("clicker_session={trainer}");
    let response = app.get_page("/admin", Some(&cookie)).await;
    assert_eq!(response.status(), StatusCode::SEE_OTHER);
    assert_eq!(location(&response), "/admin/login");
    // Nor can a trainer's token sign in.
    let response = app
        .post_form("/admin/login", None, &[("token", &trainer)])
        .await;
    assert_eq!(response.status(), StatusCode::UNAUTHORIZED);
}

/// Everything a dashboard form could change, to compare before and after forged posts.
async fn dashboard_state(app: &TestApp, admin: &common::AdminSession, external: i64) -> String {
    let experiments: Vec<_> = app
        .store()
        .list_experiments()
        .await
        .unwrap()
        .into_iter()
        .map(|e| (e.id.0, e.name, e.status, e.config_json))
        .collect();
    let invites: Vec<_> = app
        .store()
        .list_invites(ExperimentId(1))
        .await
        .unwrap()
        .into_iter()
        .map(|i| (i.id, i.revoked))
        .collect();
    let tokens: Vec<_> = app
        .store()
        .list_client_tokens(ExperimentId(external))
        .await
        .unwrap()
        .into_iter()
        .map(|t| (t.id, t.revoked_at))
        .collect();
    let trainers: Vec<_> = app
        .store()
        .list_trainers()
        .await
        .unwrap()
        .into_iter()
        .map(|t| (t.id.0, t.status))
        .collect();
    let signed_in = app.get_page("/admin", Some(&admin.cookie)).await.status();
    format!("{experiments:?} {invites:?} {tokens:?} {trainers:?} {signed_in}")
}

#[tokio::test]
async fn every_dashboard_form_without_or_with_a_wrong_csrf_token_is_refused_and_changes_nothing() {
    let app = TestApp::spawn().await;
    let admin = app.admin_session().await;
    let (trainer, _) = trainer_with_a_label(&app).await;
    let external = app.external_experiment("robot", json!({})).await;
    let ok = [("csrf", admin.csrf.as_str())];
    let made = app
        .post_form(
            &format!("/admin/experiments/{external}/client-tokens"),
            Some(&admin.cookie),
            &ok,
        )
        .await;
    assert_eq!(made.status(), StatusCode::CREATED);
    let made = app
        .post_form("/admin/experiments/1/invites", Some(&admin.cookie), &ok)
        .await;
    assert_eq!(made.status(), StatusCode::CREATED);
    let token = app
        .store()
        .list_client_tokens(ExperimentId(external))
        .await
        .unwrap()[0]
        .id;
    let invite = app.store().list_invites(ExperimentId(1)).await.unwrap()[0].id;
    // Each form that changes something while everything is running and valid…
    let while_running = [
        "/admin/logout".to_string(),
        "/admin/experiments".into(),
        "/admin/experiments/1/pause".into(),
        "/admin/experiments/1/invites".into(),
        "/admin/experiments/1/settings".into(),
        format!("/admin/experiments/{external}/client-tokens"),
        format!("/admin/experiments/{external}/client-tokens/{token}/revoke"),
        format!("/admin/experiments/1/invites/{invite}/revoke"),
        format!("/admin/experiments/1/trainers/{trainer}/pause"),
    ];
    // …and the two that undo a pause.
    let while_paused = [
        "/admin/experiments/1/resume".to_string(),
        format!("/admin/experiments/1/trainers/{trainer}/resume"),
    ];
    // Every POST route of the dashboard but the sign-in is listed (the trainer route twice).
    let routes = include_str!("../src/http/dashboard.rs")
        .matches("post(")
        .count()
        + include_str!("../src/http/dashboard/experiment.rs")
            .matches("post(")
            .count();
    assert_eq!(
        while_running.len() + while_paused.len() - 1,
        routes - 1,
        "a dashboard POST route is missing from this test"
    );
    // What a valid form would send, so only the CSRF token is wrong or missing.
    let fields = [
        ("name", "forged"),
        ("env", "cartpole"),
        ("note", "forged"),
        ("redundancy", "5"),
        ("max_uses", "9"),
    ];
    let forge = |paths: Vec<String>| {
        let app = &app;
        let admin = &admin;
        async move {
            for csrf in [None, Some("0123456789abcdef0123456789abcdef")] {
                let mut form: Vec<(&str, &str)> = fields.to_vec();
                if let Some(csrf) = csrf {
                    form.push(("csrf", csrf));
                }
                for path in &paths {
                    let before = dashboard_state(app, admin, external).await;
                    let response = app.post_form(path, Some(&admin.cookie), &form).await;
                    assert_eq!(response.status(), StatusCode::FORBIDDEN, "{path} {csrf:?}");
                    let after = dashboard_state(app, admin, external).await;
                    assert_eq!(before, after, "{path} {csrf:?} changed something");
                }
            }
        }
    };
    forge(while_running.to_vec()).await;
    for path in [
        "/admin/experiments/1/pause".to_string(),
        format!("/admin/experiments/1/trainers/{trainer}/pause"),
    ] {
        let response = app.post_form(&path, Some(&admin.cookie), &ok).await;
        assert_eq!(response.status(), StatusCode::SEE_OTHER, "{path}");
    }
    assert_eq!(status_of(&app, 1).await, ExperimentStatus::Paused);
    forge(while_paused.to_vec()).await;
    assert_eq!(status_of(&app, 1).await, ExperimentStatus::Paused);
}

#[tokio::test]
async fn the_create_form_makes_an_experiment_with_its_settings() {
    let app = TestApp::spawn().await;
    let admin = app.admin_session().await;
    let response = app
        .post_form(
            "/admin/experiments",
            Some(&admin.cookie),
            &[
                ("csrf", &admin.csrf),
                ("name", "pendulum crowd"),
                ("env", "pendulum"),
                ("redundancy", "3"),
                ("gold_rate", "0.1"),
                ("quota", "40"),
                ("watch_quota_seconds", "180"),
                ("completion_code", "C0DE-42"),
                (
                    "instructions",
                    "Pick the clip where the pendulum **stays up**.",
                ),
                ("total_labels", "200"),
                ("total_timesteps", ""),
                ("seed", "7"),
                ("query", "uniform"),
                ("feedback", "both"),
                ("words", "graded"),
                ("rule", "control_sharing"),
            ],
        )
        .await;
    assert_eq!(response.status(), StatusCode::SEE_OTHER);
    let row = app
        .store()
        .experiment_by_name("pendulum crowd")
        .await
        .unwrap()
        .expect("created");
    assert_eq!(
        location(&response),
        format!("/admin/experiments/{}", row.id)
    );
    assert_eq!(row.env_id, "pendulum");
    let config: Value = serde_json::from_str(&row.config_json).unwrap();
    assert_eq!(config["redundancy"], 3);
    assert_eq!(config["gold_rate"], 0.1);
    assert_eq!(config["quota"], 40);
    assert_eq!(config["watch_quota_seconds"], 180.0);
    assert_eq!(config["completion_code"], "C0DE-42");
    assert_eq!(config["total_labels"], 200);
    assert_eq!(config["total_timesteps"], Value::Null);
    assert_eq!(config["seed"], 7);
    assert_eq!(config["query"], "uniform");
    assert_eq!(config["feedback"], "both");
    let words: Vec<(&str, f64)> = config["evaluative"]["vocabulary"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| (w["word"].as_str().unwrap(), w["value"].as_f64().unwrap()))
        .collect();
    assert_eq!(
        words,
        [
            ("excellent", 10.0),
            ("good", 5.0),
            ("bad", -5.0),
            ("terrible", -10.0),
            ("goal", 100.0)
        ]
    );
    assert_eq!(
        config["evaluative"]["combination"],
        json!({"rule": "control_sharing"})
    );
    // Blank fields keep the defaults.
    assert_eq!(config["queue_ahead"], 6);
    let page = app
        .get_page(&location(&response), Some(&admin.cookie))
        .await;
    assert_eq!(page.status(), StatusCode::OK);
    let page = page.text().await.unwrap();
    assert!(page.contains("pendulum crowd"));
    assert!(
        page.contains("<dt>Presses teach by</dt><dd>control_sharing</dd>"),
        "{page}"
    );
}

#[tokio::test]
async fn a_bad_field_re_renders_the_form_with_422_its_values_and_no_row() {
    let app = TestApp::spawn().await;
    let admin = app.admin_session().await;
    for (field, value, message) in [
        ("redundancy", "99", "redundancy must be 1-10"),
        ("seed", "seven", "seed must be a number"),
        ("env", "tetris", "unknown environment"),
        (
            "feedback",
            "sometimes",
            "feedback must be pairs, evaluative or both",
        ),
        ("words", "loud", "words must be one of good_bad, graded"),
        (
            "rule",
            "magic",
            "the rule must be one of tamer, reward_shaping",
        ),
    ] {
        let mut fields = vec![
            ("csrf", admin.csrf.as_str()),
            ("name", "kept name"),
            ("env", "cartpole"),
            ("instructions", "Be careful & <b>quick</b>"),
        ];
        fields.retain(|(k, _)| *k != field);
        fields.push((field, value));
        let response = app
            .post_form("/admin/experiments", Some(&admin.cookie), &fields)
            .await;
        assert_eq!(
            response.status(),
            StatusCode::UNPROCESSABLE_ENTITY,
            "{field}"
        );
        let body = response.text().await.unwrap();
        assert!(body.contains(message), "{field}: {body}");
        assert!(body.contains("value=\"kept name\""), "{body}");
        assert!(body.contains("Be careful &#38; &#60;b&#62;quick"), "{body}");
        assert_eq!(app.store().list_experiments().await.unwrap().len(), 1);
    }
    // A form that cannot be read at all (a field twice) is the dashboard's error page, not
    // axum's plain text.
    let unreadable = app
        .post_form(
            "/admin/experiments",
            Some(&admin.cookie),
            &[("csrf", &admin.csrf), ("name", "x"), ("name", "y")],
        )
        .await;
    assert_eq!(unreadable.status(), StatusCode::UNPROCESSABLE_ENTITY);
    assert!(unreadable.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/html"));
    let body = unreadable.text().await.unwrap();
    assert!(
        body.contains("this form could not be read") && body.contains("duplicate field"),
        "{body}"
    );
    // A name taken already is refused too, and the form comes back.
    let taken = app.store().list_experiments().await.unwrap()[0]
        .name
        .clone();
    let response = app
        .post_form(
            "/admin/experiments",
            Some(&admin.cookie),
            &[("csrf", &admin.csrf), ("name", &taken), ("env", "cartpole")],
        )
        .await;
    assert_eq!(response.status(), StatusCode::CONFLICT);
    assert!(response.text().await.unwrap().contains("already exists"));
    assert_eq!(app.store().list_experiments().await.unwrap().len(), 1);
    // Presses for a client's own environment are taken: it uploads clips for /watch.
    let response = app
        .post_form(
            "/admin/experiments",
            Some(&admin.cookie),
            &[
                ("csrf", &admin.csrf),
                ("name", "watch outside"),
                ("env", "external"),
                ("feedback", "evaluative"),
            ],
        )
        .await;
    assert_eq!(response.status(), StatusCode::SEE_OTHER);
    assert_eq!(app.store().list_experiments().await.unwrap().len(), 2);
}

#[tokio::test]
async fn pause_and_resume_forms_change_the_status() {
    let app = TestApp::spawn().await;
    let admin = app.admin_session().await;
    let csrf = [("csrf", admin.csrf.as_str())];
    let response = app
        .post_form("/admin/experiments/1/pause", Some(&admin.cookie), &csrf)
        .await;
    assert_eq!(response.status(), StatusCode::SEE_OTHER);
    assert_eq!(location(&response), "/admin/experiments/1");
    assert_eq!(status_of(&app, 1).await, ExperimentStatus::Paused);
    let page = app
        .page_text("/admin/experiments/1", Some(&admin.cookie))
        .await;
    assert!(page.contains("/admin/experiments/1/resume"), "{page}");
    let response = app
        .post_form("/admin/experiments/1/resume", Some(&admin.cookie), &csrf)
        .await;
    assert_eq!(response.status(), StatusCode::SEE_OTHER);
    assert_eq!(status_of(&app, 1).await, ExperimentStatus::Running);
    let missing = app
        .post_form("/admin/experiments/99/pause", Some(&admin.cookie), &csrf)
        .await;
    assert_eq!(missing.status(), StatusCode::NOT_FOUND);
}

#[tokio::test]
async fn an_invite_shows_its_join_url_once_and_can_be_revoked() {
    let app = TestApp::spawn().await;
    let admin = app.admin_session().await;
    let response = app
        .post_form(
            "/admin/experiments/1/invites",
            Some(&admin.cookie),
            &[("csrf", &admin.csrf), ("max_uses", "1"), ("note", "pilot")],
        )
        .await;
    assert_eq!(response.status(), StatusCode::CREATED);
    let body = response.text().await.unwrap();
    let start = body.find("/join/").expect("a join URL") + "/join/".len();
    let code: String = body[start..]
        .chars()
        .take_while(|c| c.is_ascii_hexdigit())
        .collect();
    assert_eq!(code.len(), 32, "{body}");
    assert!(body.contains("PROLIFIC_PID={{%PROLIFIC_PID%}}"), "{body}");
    // MTurk can only send workers to it by a survey link: Clicker refuses to be framed.
    assert!(body.contains("survey-link HIT"), "{body}");
    let invite = app
        .store()
        .usable_invite(&hash_token(&code))
        .await
        .unwrap()
        .expect("the code admits someone");
    assert_eq!(invite.experiment_id, ExperimentId(1));
    assert_eq!(invite.max_uses, Some(1));
    assert_eq!(invite.note, "pilot");
    // Shown once: the page afterwards lists the invite by its prefix only.
    let page = app
        .page_text("/admin/experiments/1", Some(&admin.cookie))
        .await;
    assert!(!page.contains(&code));
    assert!(page.contains(&code[..6]));

    let bad = app
        .post_form(
            "/admin/experiments/1/invites",
            Some(&admin.cookie),
            &[("csrf", &admin.csrf), ("max_uses", "0")],
        )
        .await;
    assert_eq!(bad.status(), StatusCode::UNPROCESSABLE_ENTITY);
    // A refused form comes back as it was typed, to be corrected rather than typed again.
    let typo = app
        .post_form(
            "/admin/experiments/1/invites",
            Some(&admin.cookie),
            &[
                ("csrf", &admin.csrf),
                ("max_uses", "abc"),
                ("expires_in_hours", "48"),
                ("note", "wave <2>"),
            ],
        )
        .await;
    assert_eq!(typo.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let body = typo.text().await.unwrap();
    for kept in [
        "name=\"max_uses\" inputmode=\"numeric\" value=\"abc\"",
        "name=\"expires_in_hours\" inputmode=\"decimal\" value=\"48\"",
        "name=\"note\" maxlength=\"200\" value=\"wave &#60;2&#62;\"",
    ] {
        assert!(body.contains(kept), "{kept} in {body}");
    }
    assert_eq!(
        app.store()
            .list_invites(ExperimentId(1))
            .await
            .unwrap()
            .len(),
        1
    );

    let response = app
        .post_form(
            &format!("/admin/experiments/1/invites/{}/revoke", invite.id),
            Some(&admin.cookie),
            &[("csrf", &admin.csrf)],
        )
        .await;
    assert_eq!(response.status(), StatusCode::SEE_OTHER);
    let invites = app.store().list_invites(ExperimentId(1)).await.unwrap();
    assert!(invites[0].revoked);
}

#[tokio::test]
async fn the_experiment_page_draws_every_plot_as_inline_svg() {
    let app = TestApp::spawn().await;
    let admin = app.admin_session().await;
    let (trainer, _) = trainer_with_a_label(&app).await;
    let store = app.store();
    let e = ExperimentId(1);
    for (step, value) in [(2048, 20.0), (4096, 80.0), (6144, 200.0)] {
        store
            .record_metric(e, step, "mean_true_return", value)
            .await
            .unwrap();
        store
            .record_metric(e, step, "rollout_true_return", value * 0.9)
            .await
            .unwrap();
        store
            .record_metric(e, step, "rollout_predicted_return", value / 50.0)
            .await
            .unwrap();
        store
            .record_metric(e, step, "reward_val_accuracy", 0.8)
            .await
            .unwrap();
    }
    let response = app
        .get_page("/admin/experiments/1", Some(&admin.cookie))
        .await;
    assert_eq!(response.status(), StatusCode::OK);
    assert_eq!(response.headers()["cache-control"], "no-store");
    let body = response.text().await.unwrap();
    assert!(body.matches("<svg").count() >= 4, "{body}");
    assert!(body.contains("Reward-hacking alarm"));
    assert!(body.contains("predicted return r̂"));
    // reward_true_agreement has no points yet: its legend says so.
    assert!(
        body.contains("agreement with the true reward — no data yet"),
        "{body}"
    );
    // The seeded pair's clips, with their true returns (admins may see them).
    assert!(body.contains(".gif\""), "{body}");
    assert!(body.contains("true return 5.0") || body.contains("true return 1.0"));
    // The trainer row, with a pause button.
    assert!(body.contains("Ada"));
    assert!(body.contains(&format!("/admin/experiments/1/trainers/{trainer}/pause")));
    // CSP: no inline script or style; the one script is a file of this origin.
    assert_eq!(
        body.matches("<script").count(),
        body.matches("<script src=\"/static/admin.js\" defer></script>")
            .count(),
        "{body}"
    );
    assert!(!body.contains("style="));
    // The part that changes comes alone too, for that script to put in place.
    let live = app
        .get_page("/admin/experiments/1/live", Some(&admin.cookie))
        .await;
    assert_eq!(live.status(), StatusCode::OK);
    assert_eq!(live.headers()["cache-control"], "no-store");
    let live = live.text().await.unwrap();
    assert!(
        live.contains("Reward-hacking alarm") && live.contains("Ada"),
        "{live}"
    );
    assert!(!live.contains("<html") && !live.contains("Settings trainers meet"));
    let anonymous = app.get_page("/admin/experiments/1/live", None).await;
    assert_eq!(anonymous.status(), StatusCode::SEE_OTHER);

    let overview = app.page_text("/admin", Some(&admin.cookie)).await;
    assert!(overview.contains("class=\"spark\""), "{overview}");
    assert!(overview.contains("200.0"), "latest true return: {overview}");
    let table = app.page_text("/admin/live", Some(&admin.cookie)).await;
    assert!(
        table.contains("200.0") && !table.contains("New experiment"),
        "{table}"
    );
}

#[tokio::test]
async fn an_empty_experiment_says_no_data_yet_in_each_plot() {
    let app = TestApp::spawn().await;
    let admin = app.admin_session().await;
    let body = app
        .page_text("/admin/experiments/1", Some(&admin.cookie))
        .await;
    assert_eq!(body.matches("<svg").count(), 4, "{body}");
    assert_eq!(body.matches(">no data yet</text>").count(), 4, "{body}");
    let missing = app
        .get_page("/admin/experiments/42", Some(&admin.cookie))
        .await;
    assert_eq!(missing.status(), StatusCode::NOT_FOUND);
    let bad = app
        .get_page("/admin/experiments/abc", Some(&admin.cookie))
        .await;
    assert_eq!(bad.status(), StatusCode::NOT_FOUND);
}

#[tokio::test]
async fn a_trainer_is_paused_and_resumed_from_the_trainers_table() {
    let app = TestApp::spawn().await;
    let admin = app.admin_session().await;
    let (trainer, token) = trainer_with_a_label(&app).await;
    let path = format!("/admin/experiments/1/trainers/{trainer}/pause");
    let response = app
        .post_form(&path, Some(&admin.cookie), &[("csrf", &admin.csrf)])
        .await;
    assert_eq!(response.status(), StatusCode::SEE_OTHER);
    let row = app.store().trainer(trainer).await.unwrap().unwrap();
    assert_eq!(row.status, TrainerStatus::Paused);
    app.seed_pair(2.0, 6.0).await;
    let refused = app.get("/api/v1/tasks/next", Some(&token)).await;
    assert_eq!(refused.status(), StatusCode::FORBIDDEN, "paused: no tasks");
    let path = format!("/admin/experiments/1/trainers/{trainer}/resume");
    let response = app
        .post_form(&path, Some(&admin.cookie), &[("csrf", &admin.csrf)])
        .await;
    assert_eq!(response.status(), StatusCode::SEE_OTHER);
    let row = app.store().trainer(trainer).await.unwrap().unwrap();
    assert_eq!(row.status, TrainerStatus::Active);
    let next = app.get("/api/v1/tasks/next", Some(&token)).await;
    assert_eq!(next.status(), StatusCode::OK, "resumed: tasks again");
    // Both changes are kept, made by the admin on experiment 1's page, for the audit.
    let csv = app
        .get_page(
            "/admin/experiments/1/status-changes.csv",
            Some(&admin.cookie),
        )
        .await;
    assert_eq!(csv.status(), StatusCode::OK);
    assert!(csv.headers()["content-disposition"]
        .to_str()
        .unwrap()
        .contains("experiment-1-status-changes.csv"));
    let text = csv.text().await.unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(
        lines[0],
        "id,trainer_id,status,reason,changed_by,experiment_id,created_at_ms"
    );
    assert_eq!(lines.len(), 3, "{text}");
    assert!(
        lines[1].starts_with(&format!("1,{trainer},paused,paused by an admin,admin,1,")),
        "{text}"
    );
    assert!(
        lines[2].starts_with(&format!("2,{trainer},active,,admin,1,")),
        "{text}"
    );
    let anonymous = app
        .get_page("/admin/experiments/1/status-changes.csv", None)
        .await;
    assert_ne!(anonymous.status(), StatusCode::OK);
}

#[tokio::test]
async fn labels_export_as_jsonl_and_csv() {
    let app = TestApp::spawn().await;
    let admin = app.admin_session().await;
    let (trainer, _) = trainer_with_a_label(&app).await;
    let response = app
        .get_page("/admin/experiments/1/export.csv", Some(&admin.cookie))
        .await;
    assert_eq!(response.status(), StatusCode::OK);
    assert!(response.headers()["content-disposition"]
        .to_str()
        .unwrap()
        .contains("experiment-1-labels.csv"));
    let csv = response.text().await.unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 2, "{csv}");
    // The records of `clicker export`: with the env and both segments' true returns.
    assert!(
        lines[0].starts_with("id,experiment_id,env,task_id,trainer_id,choice"),
        "{csv}"
    );
    assert!(
        lines[0].contains("left_true_return,right_true_return"),
        "{csv}"
    );
    assert!(lines[1].contains(&format!(",{trainer},right,")), "{csv}");
    assert!(lines[1].contains(",cartpole,"), "{csv}");

    let jsonl = app
        .page_text("/admin/experiments/1/export.jsonl", Some(&admin.cookie))
        .await;
    let rows: Vec<Value> = jsonl
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), 1);
    assert_eq!(rows[0]["choice"], "right");
    assert_eq!(rows[0]["response_ms"], 1500);
    assert_eq!(rows[0]["left_true_return"], 1.0, "{jsonl}");
    assert_eq!(rows[0]["right_true_return"], 5.0, "{jsonl}");
}

#[tokio::test]
async fn signing_out_ends_the_session() {
    let app = TestApp::spawn().await;
    let admin = app.admin_session().await;
    let response = app
        .post_form(
            "/admin/logout",
            Some(&admin.cookie),
            &[("csrf", &admin.csrf)],
        )
        .await;
    assert_eq!(response.status(), StatusCode::SEE_OTHER);
    assert_eq!(location(&response), "/admin/login");
    let cleared = response.headers()["set-cookie"]
        .to_str()
        .unwrap()
        .to_string();
    assert!(cleared.contains("Max-Age=0"), "{cleared}");
    let after = app.get_page("/admin", Some(&admin.cookie)).await;
    assert_eq!(after.status(), StatusCode::SEE_OTHER);
}

#[tokio::test]
async fn a_sign_in_posted_from_another_site_is_refused() {
    let app = TestApp::spawn().await;
    let response = common::no_redirects()
        .post(format!("{}/admin/login", app.url))
        .header("content-type", "application/x-www-form-urlencoded")
        .header("origin", "https://evil.example")
        .body(common::form_body(&[("token", ADMIN_TOKEN)]))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), StatusCode::FORBIDDEN);
    assert!(response.headers().get("set-cookie").is_none());
    // From our own page it works.
    let response = common::no_redirects()
        .post(format!("{}/admin/login", app.url))
        .header("content-type", "application/x-www-form-urlencoded")
        .header("origin", app.url.clone())
        .body(common::form_body(&[("token", ADMIN_TOKEN)]))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), StatusCode::SEE_OTHER);
}

#[tokio::test]
async fn a_failed_experiment_shows_its_error_config_and_a_resume_button() {
    let app = TestApp::spawn().await;
    let admin = app.admin_session().await;
    app.store()
        .set_experiment_status(
            ExperimentId(1),
            ExperimentStatus::Failed,
            Some("worker panicked: <nan> in loss"),
        )
        .await
        .unwrap();
    let body = app
        .page_text("/admin/experiments/1", Some(&admin.cookie))
        .await;
    assert!(body.contains("badge-failed"), "{body}");
    assert!(
        body.contains("worker panicked: &#60;nan&#62; in loss"),
        "{body}"
    );
    assert!(body.contains("/admin/experiments/1/resume"));
    assert!(!body.contains("/admin/experiments/1/pause"));
    assert!(
        body.contains("&#34;redundancy&#34;: 1"),
        "config JSON: {body}"
    );
    let overview = app.page_text("/admin", Some(&admin.cookie)).await;
    assert!(overview.contains("badge-failed"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_experiment_page_says_what_the_worker_waits_for_and_when_no_trainer_can_give_it() {
    let app = TestApp::spawn_with(|c| {
        c.start_workers = true;
        c.default_experiment = clicker::config::ExperimentConfig {
            seed: 3,
            total_labels: Some(20),
            total_timesteps: Some(4096),
            first_fit_labels: Some(5),
            quota: Some(1),
            ..Default::default()
        };
    })
    .await;
    let admin = app.admin_session().await;
    let worker_state = || async {
        let e: Value = app
            .get_json("/api/v1/experiments/1", Some(ADMIN_TOKEN))
            .await;
        e.get("worker").cloned()
    };
    // The initial policy's segments are rolled out for the first pairs, then it waits.
    let waiting = eventually(
        "the worker waits for the first labels",
        std::time::Duration::from_secs(120),
        || async {
            worker_state()
                .await
                .filter(|w| w["state"] == "waiting_for_labels")
        },
    )
    .await;
    let message = waiting["message"].as_str().unwrap();
    assert!(
        message.contains("first fit once 5 are in") && message.contains("and 0 are"),
        "{message}"
    );
    let page = || async {
        app.page_text("/admin/experiments/1", Some(&admin.cookie))
            .await
    };
    let body = page().await;
    assert!(body.contains("<dd>waiting for labels</dd>"), "{body}");
    assert!(
        body.contains("Worker: waiting for the first labels"),
        "{body}"
    );
    assert!(body.contains("Nobody has joined yet"), "{body}");
    let overview = app.page_text("/admin", Some(&admin.cookie)).await;
    assert!(
        overview.contains("class=\"worker-message\">waiting for the first labels"),
        "{overview}"
    );

    // The only trainer gives the one label of their quota: none can give the rest.
    let token = app.new_trainer("Ada").await;
    let next = app
        .get("/api/v1/tasks/next?experiment=1", Some(&token))
        .await;
    assert_eq!(next.status(), StatusCode::OK);
    let task: Value = next.json().await.unwrap();
    let labelled = app
        .post_json(
            &format!("/api/v1/tasks/{}/label", task["id"]),
            Some(&token),
            &json!({"choice": "left", "response_ms": 900}),
        )
        .await;
    assert_eq!(labelled.status(), StatusCode::CREATED);
    let body = eventually(
        "the page says no trainer can give more",
        std::time::Duration::from_secs(30),
        || async {
            let body = page().await;
            body.contains("and 1 are").then_some(body)
        },
    )
    .await;
    assert!(
        body.contains("Every trainer has given the quota (1 label) or is paused"),
        "{body}"
    );
    assert!(!body.contains("Nobody has joined yet"));

    // Paused, no worker runs: the page says so and the API leaves the field out.
    let paused = app
        .post_json("/api/v1/experiments/1/pause", Some(ADMIN_TOKEN), &json!({}))
        .await;
    assert_eq!(paused.status(), StatusCode::OK);
    assert_eq!(worker_state().await, None);
    let body = page().await;
    assert!(body.contains("<dd>stopped</dd>"), "{body}");
    assert!(!body.contains("Worker: "), "{body}");
}

#[tokio::test]
async fn the_settings_form_changes_what_trainers_meet_and_a_refused_one_keeps_what_was_typed() {
    let app = TestApp::spawn().await;
    let admin = app.admin_session().await;
    let config = || async {
        let row = app
            .store()
            .experiment(ExperimentId(1))
            .await
            .unwrap()
            .unwrap();
        serde_json::from_str::<Value>(&row.config_json).unwrap()
    };
    let fields = |quota: &'static str, code: &'static str| {
        vec![
            ("csrf", admin.csrf.as_str()),
            ("quota", quota),
            ("completion_code", code),
            ("pause_below_gold_accuracy", "0.6"),
            ("min_gold_labels", "8"),
            ("instructions", "Pick the clip where the pole stays up."),
        ]
    };
    let saved = app
        .post_form(
            "/admin/experiments/1/settings",
            Some(&admin.cookie),
            &fields("25", "CODE-25"),
        )
        .await;
    assert_eq!(saved.status(), StatusCode::OK);
    let body = saved.text().await.unwrap();
    assert!(
        body.contains("Saved: trainers see the new settings"),
        "{body}"
    );
    assert!(body.contains("value=\"CODE-25\""), "{body}");
    let c = config().await;
    assert_eq!(c["quota"], 25);
    assert_eq!(c["completion_code"], "CODE-25");
    assert_eq!(c["pause_below_gold_accuracy"], 0.6);
    assert_eq!(c["min_gold_labels"], 8);
    assert_eq!(c["instructions"], "Pick the clip where the pole stays up.");
    // An experiment of pairs has no watch quota to set.
    assert!(!body.contains("name=\"watch_quota_seconds\""), "{body}");

    let refused = app
        .post_form(
            "/admin/experiments/1/settings",
            Some(&admin.cookie),
            &fields("many", "CODE-26"),
        )
        .await;
    assert_eq!(refused.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let body = refused.text().await.unwrap();
    assert!(body.contains("quota must be a number"), "{body}");
    assert!(body.contains("value=\"many\"") && body.contains("value=\"CODE-26\""));
    assert_eq!(
        config().await["completion_code"],
        "CODE-25",
        "nothing changed"
    );

    // Blank clears; without the CSRF token nothing changes.
    let forged = app
        .post_form(
            "/admin/experiments/1/settings",
            Some(&admin.cookie),
            &[("quota", ""), ("completion_code", "")],
        )
        .await;
    assert_eq!(forged.status(), StatusCode::FORBIDDEN);
    assert_eq!(config().await["quota"], 25);
    let cleared = app
        .post_form(
            "/admin/experiments/1/settings",
            Some(&admin.cookie),
            &fields("", ""),
        )
        .await;
    assert_eq!(cleared.status(), StatusCode::OK);
    let c = config().await;
    assert_eq!(c["quota"], Value::Null);
    assert_eq!(c["completion_code"], Value::Null);

    // The budget as shown changes nothing; a new one is saved, and says the worker goes on.
    let mut same = fields("", "");
    same.push(("total_labels", "100"));
    let body = app
        .post_form("/admin/experiments/1/settings", Some(&admin.cookie), &same)
        .await
        .text()
        .await
        .unwrap();
    assert!(
        body.contains("value=\"100\""),
        "the form shows the budget: {body}"
    );
    assert!(!body.contains("the worker goes on"), "{body}");
    let mut more = fields("", "");
    more.push(("total_labels", "150"));
    let body = app
        .post_form("/admin/experiments/1/settings", Some(&admin.cookie), &more)
        .await
        .text()
        .await
        .unwrap();
    assert!(
        body.contains("the worker goes on from its checkpoint"),
        "{body}"
    );
    assert_eq!(config().await["total_labels"], 150);
}

/// The trainers table adds up to the experiment's labels: the admin token's own labels (it
/// may label, to try a study out) are a row marked as the admin's, without a pause button
/// and outside the crowd's counts; a trainer who only skipped is a row with their skips.
#[tokio::test]
async fn the_trainers_table_adds_up_to_the_labels_with_the_admins_own_and_a_skippers_row() {
    let app = TestApp::spawn().await;
    let admin = app.admin_session().await;
    let (labeller, _) = trainer_with_a_label(&app).await;
    let pair = app.seed_pair(1.0, 2.0).await;
    let handed: Value = app
        .get_json("/api/v1/tasks/next?experiment=1", Some(ADMIN_TOKEN))
        .await;
    assert_eq!(handed["id"], pair.0);
    let labelled = app
        .post_json(
            &format!("/api/v1/tasks/{}/label", pair.0),
            Some(ADMIN_TOKEN),
            &json!({"choice": "right"}),
        )
        .await;
    assert_eq!(labelled.status(), StatusCode::CREATED);
    let skipper = app.new_trainer("Skipper").await;
    let skipped_pair = app.seed_pair(3.0, 4.0).await;
    let skipped = app
        .post_json(
            &format!("/api/v1/tasks/{}/skip", skipped_pair.0),
            Some(&skipper),
            &json!({}),
        )
        .await;
    assert!(skipped.status().is_success(), "{}", skipped.status());

    let experiment = app
        .get_json("/api/v1/experiments/1", Some(ADMIN_TOKEN))
        .await;
    // The labels by answer add up too: Ada's one and the admin's "right".
    let by_choice = &experiment["labels_by_choice"];
    let answers: i64 = ["left", "right", "equal", "cant_tell"]
        .iter()
        .map(|c| by_choice[c].as_i64().expect("a count"))
        .sum();
    assert_eq!(
        answers,
        experiment["labels"].as_i64().unwrap(),
        "{experiment}"
    );
    assert!(by_choice["right"].as_i64().unwrap() >= 1, "{experiment}");
    let table = app
        .get_json("/api/v1/experiments/1/trainers", Some(ADMIN_TOKEN))
        .await;
    let rows = table["trainers"].as_array().unwrap();
    let sum: i64 = rows.iter().map(|r| r["labels"].as_i64().unwrap()).sum();
    assert_eq!(sum, experiment["labels"].as_i64().unwrap(), "{table}");
    assert_eq!(rows.len(), 3, "{table}");
    let admin_row = rows
        .iter()
        .find(|r| r["role"] == "admin")
        .expect("the admin's row");
    assert_eq!(admin_row["labels"], 1);
    assert_eq!(
        admin_row["agreement_pairs"], 0,
        "nobody else labelled its pair"
    );
    let skipper_row = rows
        .iter()
        .find(|r| r["display_name"] == "Skipper")
        .expect("the skipper's row");
    assert_eq!(
        (skipper_row["skips"].clone(), skipper_row["role"].clone()),
        (json!(1), json!("trainer"))
    );

    let page = app
        .page_text("/admin/experiments/1", Some(&admin.cookie))
        .await;
    assert!(page.contains("admin token</span>"), "{page}");
    assert!(page.contains("<dt>Answers</dt><dd>left "), "{page}");
    let admin_id = admin_row["trainer_id"].as_i64().unwrap();
    assert!(
        !page.contains(&format!("/trainers/{admin_id}/pause")),
        "{page}"
    );
    assert!(page.contains(&format!("/trainers/{labeller}/pause")));
    // The crowd is the two trainers, not the admin.
    assert!(
        page.contains("3 in all (one of them the admin token's own labels):")
            && page.contains("<strong>2</strong> still in it"),
        "{page}"
    );
    let csv = app
        .get_page("/admin/experiments/1/trainers.csv", Some(&admin.cookie))
        .await
        .text()
        .await
        .unwrap();
    let admin_line = csv
        .lines()
        .find(|l| l.starts_with(&format!("{admin_id},")))
        .expect("the admin's line");
    assert!(admin_line.ends_with(",admin,0"), "{admin_line}");
}

#[tokio::test]
async fn a_study_of_many_trainers_lists_the_200_with_most_labels_and_exports_all_as_csv() {
    use clicker::store::Role;
    let app = TestApp::spawn().await;
    let admin = app.admin_session().await;
    let (labelled, _) = trainer_with_a_label(&app).await;
    let store = app.store();
    for i in 0..200 {
        let name = format!("p{i}");
        let hash = format!("p{i}-hash");
        let t = store
            .create_trainer(&name, Role::Trainer, &hash)
            .await
            .unwrap();
        store
            .enrol(t, ExperimentId(1), &Default::default())
            .await
            .unwrap();
    }
    let body = app
        .page_text("/admin/experiments/1", Some(&admin.cookie))
        .await;
    assert!(
        body.contains("The 200 with the most labels of 201 trainers are shown"),
        "{body}"
    );
    assert_eq!(
        body.matches("/trainers/").count(),
        200,
        "one pause form per row"
    );
    assert!(
        body.contains(&format!("/trainers/{labelled}/pause")),
        "the one with a label"
    );

    let csv = app
        .get_page("/admin/experiments/1/trainers.csv", Some(&admin.cookie))
        .await;
    assert_eq!(csv.status(), StatusCode::OK);
    assert_eq!(csv.headers()["content-type"], "text/csv; charset=utf-8");
    let text = csv.text().await.unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 202, "a header and every trainer");
    assert!(lines[0].starts_with("trainer_id,display_name,platform,external_id,status,"));
    assert!(lines[0].ends_with(
        ",completed_at_ms,completed_by,study_id,session_id,later_session_ids,enrolled_at_ms,\
         role,agreement_pairs"
    ));
    assert!(lines.iter().all(|l| l.split(',').count() == 25), "{text}");
    assert!(
        lines[1].starts_with(&format!("{labelled},Ada,,,active,,1,")),
        "{}",
        lines[1]
    );
    // Without the admin's cookie it is the sign-in page, not the data.
    let anonymous = app
        .get_page("/admin/experiments/1/trainers.csv", None)
        .await;
    assert_ne!(anonymous.status(), StatusCode::OK);
}

#[tokio::test]
async fn an_external_experiments_page_shows_its_uploads_and_nothing_of_a_worker_it_has_not() {
    let app = TestApp::spawn().await;
    let admin = app.admin_session().await;
    let created: serde_json::Value = app
        .post_json(
            "/api/v1/experiments",
            Some(ADMIN_TOKEN),
            &serde_json::json!({"name": "robot", "env": "external", "config": {"pairing": "client"}}),
        )
        .await
        .json()
        .await
        .unwrap();
    let id = created["id"].as_i64().unwrap();
    let meta = serde_json::json!({"true_rewards": [1.0, 1.0, 1.0, 0.5]});
    for meta in [None, Some(&meta)] {
        let uploaded = app
            .upload_clip(id, "segments", ADMIN_TOKEN, &common::gif(4, 16), meta)
            .await;
        assert_eq!(uploaded.status(), StatusCode::CREATED);
    }
    let body = app
        .page_text(&format!("/admin/experiments/{id}"), Some(&admin.cookie))
        .await;
    assert!(body.contains("none: your client trains"), "{body}");
    assert!(body.contains("Latest uploads"), "{body}");
    assert!(body.contains("true return 3.5"), "{body}");
    assert!(body.contains("true return not sent"), "{body}");
    for absent in [
        "Env steps",
        "Reward model",
        "Reward-hacking alarm",
        "Total timesteps",
        "stopped",
    ] {
        assert!(
            !body.contains(absent),
            "{absent:?} on an external experiment's page"
        );
    }
    let overview = app.page_text("/admin/live", Some(&admin.cookie)).await;
    let row = overview
        .split("<tr>")
        .find(|r| r.contains(">robot</a>"))
        .expect("the overview lists it");
    assert!(
        !row.contains(">v0<"),
        "no policy or reward model of ours: {row}"
    );
    assert!(
        overview.contains(">v0<"),
        "the default experiment's versions"
    );
    // A built-in experiment's page still has them all.
    let builtin = app
        .page_text("/admin/experiments/1", Some(&admin.cookie))
        .await;
    for present in [
        "Env steps",
        "Reward model",
        "Reward-hacking alarm",
        "Total timesteps",
    ] {
        assert!(
            builtin.contains(present),
            "{present:?} missing on a built-in experiment's page"
        );
    }
}

#[tokio::test]
async fn a_client_token_made_on_the_page_is_shown_once_works_and_is_revoked_there() {
    let app = TestApp::spawn().await;
    let admin = app.admin_session().await;
    let id = app.external_experiment("robot", json!({})).await;
    let made = app
        .post_form(
            &format!("/admin/experiments/{id}/client-tokens"),
            Some(&admin.cookie),
            &[("csrf", &admin.csrf), ("note", "lab machine")],
        )
        .await;
    assert_eq!(made.status(), StatusCode::CREATED);
    let body = made.text().await.unwrap();
    let start = body
        .find("<code class=\"join-url\">")
        .expect("the new token")
        + 23;
    let token: String = body[start..]
        .chars()
        .take_while(|c| c.is_ascii_hexdigit())
        .collect();
    assert_eq!(token.len(), 64, "{body}");
    let upload = app
        .upload_clip(id, "segments", &token, &common::gif(4, 16), None)
        .await;
    assert_eq!(upload.status(), StatusCode::CREATED, "the token works");

    let page = app
        .page_text(&format!("/admin/experiments/{id}"), Some(&admin.cookie))
        .await;
    assert!(!page.contains(&token), "shown only once");
    assert!(page.contains("lab machine"));
    let listed = app
        .store()
        .list_client_tokens(ExperimentId(id))
        .await
        .unwrap();
    let revoked = app
        .post_form(
            &format!(
                "/admin/experiments/{id}/client-tokens/{}/revoke",
                listed[0].id
            ),
            Some(&admin.cookie),
            &[("csrf", &admin.csrf)],
        )
        .await;
    assert_eq!(revoked.status(), StatusCode::SEE_OTHER);
    let upload = app
        .upload_clip(id, "segments", &token, &common::gif(4, 16), None)
        .await;
    assert_eq!(upload.status(), StatusCode::UNAUTHORIZED, "revoked");

    // Without the form's CSRF token nothing is made; a built-in experiment has no client.
    let forged = app
        .post_form(
            &format!("/admin/experiments/{id}/client-tokens"),
            Some(&admin.cookie),
            &[("note", "forged")],
        )
        .await;
    assert_eq!(forged.status(), StatusCode::FORBIDDEN);
    // A note too long is refused, and the form keeps it.
    let long = "n".repeat(201);
    let refused = app
        .post_form(
            &format!("/admin/experiments/{id}/client-tokens"),
            Some(&admin.cookie),
            &[("csrf", &admin.csrf), ("note", &long)],
        )
        .await;
    assert_eq!(refused.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let body = refused.text().await.unwrap();
    assert!(body.contains(&format!("value=\"{long}\"")), "{body}");
    let builtin = app
        .post_form(
            "/admin/experiments/1/client-tokens",
            Some(&admin.cookie),
            &[("csrf", &admin.csrf)],
        )
        .await;
    assert_eq!(builtin.status(), StatusCode::CONFLICT);
    let builtin_page = app
        .page_text("/admin/experiments/1", Some(&admin.cookie))
        .await;
    assert!(!builtin_page.contains("Client tokens"));
    assert_eq!(
        app.store()
            .list_client_tokens(ExperimentId(id))
            .await
            .unwrap()
            .len(),
        1
    );
}
