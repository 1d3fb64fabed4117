//! REST v1 over real HTTP: the OpenAPI document matches the router, admin routes, label paging, model downloads and /metrics.

mod common;

use clicker::domain::{Choice, ExperimentId};
use clicker::store::{ExperimentStatus, ModelKind, NewLabel};
use common::{TestApp, ADMIN_TOKEN};
use reqwest::{Method, StatusCode};
use serde_json::{json, Value};

/// Every operation of the document: (method, path template, tags).
fn operations(doc: &Value) -> Vec<(Method, String, Vec<String>)> {
    let mut out = Vec::new();
    for (path, item) in doc["paths"].as_object().expect("paths") {
        for (method, op) in item.as_object().expect("path item") {
            let Ok(method) = method.to_uppercase().parse::<Method>() else {
                continue;
            };
            if !matches!(
                method,
                Method::GET | Method::POST | Method::PUT | Method::PATCH | Method::DELETE
            ) {
                continue;
            }
            let tags = op["tags"]
                .as_array()
                .map(|t| {
                    t.iter()
                        .filter_map(|s| s.as_str().map(String::from))
                        .collect()
                })
                .unwrap_or_default();
            out.push((method, path.clone(), tags));
        }
    }
    out
}

/// A template with every `{param}` replaced by 1.
fn concrete(template: &str) -> String {
    let mut out = String::new();
    let mut in_param = false;
    for c in template.chars() {
        match c {
            '{' => in_param = true,
            '}' => {
                in_param = false;
                out.push('1');
            }
            _ if in_param => {}
            _ => out.push(c),
        }
    }
    out
}

async fn document(app: &TestApp) -> Value {
    let response = app.get("/api/v1/openapi.json", None).await;
    assert_eq!(response.status(), StatusCode::OK);
    response.json().await.expect("json")
}

async fn call(app: &TestApp, method: Method, path: &str, token: Option<&str>) -> reqwest::Response {
    let mut req = app.http.request(method, format!("{}{path}", app.url));
    if let Some(t) = token {
        req = req.bearer_auth(t);
    }
    req.send().await.expect("request")
}

#[tokio::test]
async fn every_route_in_the_openapi_document_exists_and_every_expected_route_is_documented() {
    let app = TestApp::spawn().await;
    let doc = document(&app).await;
    assert!(
        doc["openapi"].as_str().unwrap_or("").starts_with('3'),
        "{}",
        doc["openapi"]
    );
    for scheme in ["admin", "client", "trainer", "session"] {
        assert!(
            doc["components"]["securitySchemes"][scheme].is_object(),
            "{scheme}"
        );
    }
    assert!(doc["components"]["schemas"]["ErrorBody"].is_object());

    let ops = operations(&doc);
    let documented: Vec<(String, String)> = ops
        .iter()
        .map(|(m, p, _)| (m.to_string(), p.clone()))
        .collect();
    let expected = [
        ("GET", "/healthz"),
        ("GET", "/metrics"),
        ("GET", "/api/v1/openapi.json"),
        ("GET", "/api/v1/tasks/next"),
        ("POST", "/api/v1/tasks/{id}/label"),
        ("GET", "/api/v1/tasks/{id}/truth"),
        ("GET", "/api/v1/segments/{id}"),
        ("GET", "/api/v1/experiments"),
        ("POST", "/api/v1/experiments"),
        ("GET", "/api/v1/experiments/{id}"),
        ("PATCH", "/api/v1/experiments/{id}"),
        ("POST", "/api/v1/experiments/{id}/pause"),
        ("POST", "/api/v1/experiments/{id}/resume"),
        ("GET", "/api/v1/experiments/{id}/labels"),
        ("GET", "/api/v1/experiments/{id}/metrics"),
        ("GET", "/api/v1/experiments/{id}/reward-model"),
        ("GET", "/api/v1/experiments/{id}/reward-model.json"),
        ("GET", "/api/v1/experiments/{id}/policy"),
        ("GET", "/api/v1/experiments/{id}/policy.json"),
        ("POST", "/api/v1/experiments/{id}/invites"),
        ("GET", "/api/v1/experiments/{id}/invites"),
        ("POST", "/api/v1/invites/{id}/revoke"),
        ("GET", "/api/v1/trainers"),
        ("POST", "/api/v1/trainers"),
        ("POST", "/api/v1/trainers/{id}/pause"),
        ("POST", "/api/v1/trainers/{id}/resume"),
        ("GET", "/api/v1/trainers/{id}/status-changes"),
        ("GET", "/api/v1/me"),
        ("GET", "/api/v1/watch/next"),
        ("POST", "/api/v1/watch/{clip_id}/presses"),
        ("GET", "/api/v1/experiments/{id}/presses"),
        ("POST", "/api/v1/experiments/{id}/segments"),
        ("POST", "/api/v1/experiments/{id}/watch-clips"),
        ("POST", "/api/v1/experiments/{id}/pairs"),
        ("POST", "/api/v1/tasks/{id}/withdraw"),
        ("POST", "/api/v1/experiments/{id}/client-tokens"),
        ("GET", "/api/v1/experiments/{id}/client-tokens"),
        ("POST", "/api/v1/client-tokens/{id}/revoke"),
    ];
    for (method, path) in expected {
        assert!(
            documented.contains(&(method.to_string(), path.to_string())),
            "{method} {path} is not in the document"
        );
    }

    for (method, template, _) in &ops {
        let path = concrete(template);
        let response = call(&app, method.clone(), &path, Some(ADMIN_TOKEN)).await;
        let status = response.status();
        assert_ne!(status, StatusCode::METHOD_NOT_ALLOWED, "{method} {path}");
        if status == StatusCode::NOT_FOUND {
            let body: Value = response.json().await.unwrap_or(Value::Null);
            assert_ne!(
                body["error"]["code"], "no_route",
                "{method} {path} is documented but not routed"
            );
            assert_eq!(
                body["error"]["code"], "not_found",
                "{method} {path}: {body}"
            );
        }
        assert!(
            !status.is_server_error(),
            "{method} {path} answered {status}"
        );
    }
}

/// The schema `schema` names, following one `$ref`.
fn resolved<'d>(doc: &'d Value, schema: &'d Value) -> &'d Value {
    match schema["$ref"].as_str() {
        Some(r) => doc
            .pointer(r.trim_start_matches('#'))
            .unwrap_or_else(|| panic!("{r} does not resolve")),
        None => schema,
    }
}

#[tokio::test]
async fn a_generated_client_reads_the_answers_and_sends_the_bodies_the_document_describes() {
    let app = TestApp::spawn().await;
    let doc = document(&app).await;
    let schema = |name: &str| doc["components"]["schemas"][name].clone();

    // The model downloads are bytes, not a JSON array of integers.
    for path in [
        "/api/v1/experiments/{id}/reward-model",
        "/api/v1/experiments/{id}/policy",
    ] {
        let ok = &doc["paths"][path]["get"]["responses"]["200"];
        let body = resolved(&doc, &ok["content"]["application/octet-stream"]["schema"]);
        assert_eq!(body["type"], "string", "{path}: {body}");
        assert_eq!(body["format"], "binary", "{path}: {body}");
        assert!(ok["headers"]["Content-Disposition"].is_object(), "{path}");
    }

    // The admin part of an experiment is a plain reference a generator can type.
    let experiment = schema("ExperimentJson").to_string();
    assert!(
        experiment.contains("#/components/schemas/ExperimentAdminJson"),
        "{experiment}"
    );
    assert!(!experiment.contains("oneOf"), "{experiment}");

    // Closed sets are enums: choices, statuses, error codes.
    let choice = resolved(&doc, &schema("LabelBody")["properties"]["choice"]).clone();
    assert_eq!(
        choice["enum"],
        json!(["left", "right", "equal", "cant_tell"]),
        "{choice}"
    );
    let status = resolved(
        &doc,
        &schema("ExperimentJson")["allOf"][1]["properties"]["status"],
    )
    .clone();
    let status = if status.is_null() {
        resolved(&doc, &schema("ExperimentJson")["properties"]["status"]).clone()
    } else {
        status
    };
    assert_eq!(
        status["enum"],
        json!(["running", "paused", "finished", "failed"]),
        "{status}"
    );
    let codes = schema("ErrorDetail")["properties"]["code"]["enum"].clone();
    for code in [
        "cross_origin",
        "closed",
        "already_labelled",
        "too_many_connections",
    ] {
        assert!(
            codes.as_array().is_some_and(|c| c.contains(&json!(code))),
            "{code} not in {codes}"
        );
    }

    // The experiment's settings are typed, down to the rule that combines presses.
    let config = schema("ExperimentConfig");
    for key in [
        "seed",
        "total_labels",
        "feedback",
        "evaluative",
        "gold_rate",
    ] {
        assert!(config["properties"][key].is_object(), "{key}: {config}");
    }
    assert_eq!(config["additionalProperties"], json!(false), "{config}");
    let rules = schema("Combination").to_string();
    for rule in ["tamer", "policy_shaping", "control_sharing"] {
        assert!(rules.contains(rule), "{rule}: {rules}");
    }
    let body = schema("CreateExperimentBody").to_string();
    assert!(
        body.contains("#/components/schemas/ExperimentConfig"),
        "{body}"
    );

    // Fields the document calls nullable take null.
    let created = app
        .post_json(
            "/api/v1/experiments",
            Some(ADMIN_TOKEN),
            &json!({"name": "nulls", "env": "external", "config": null}),
        )
        .await;
    assert_eq!(created.status(), StatusCode::CREATED);
    let created: Value = created.json().await.expect("json");
    let invite = app
        .post_json(
            &format!("/api/v1/experiments/{}/invites", created["id"]),
            Some(ADMIN_TOKEN),
            &json!({"note": null, "max_uses": null}),
        )
        .await;
    assert!(invite.status().is_success(), "{}", invite.status());
    // Those it does not, say so.
    let settings = &schema("SettingsChangeBody")["properties"];
    assert_eq!(settings["total_timesteps"]["type"], "integer", "{settings}");
    assert_eq!(settings["quota"]["type"], json!(["integer", "null"]));

    // A HEAD of tasks/next hands nothing out: another trainer still gets the only pair.
    let task = app.seed_pair(1.0, 2.0).await;
    let (prober, labeller) = (app.new_trainer("probe").await, app.new_trainer("l").await);
    let head = call(&app, Method::HEAD, "/api/v1/tasks/next", Some(&prober)).await;
    assert_eq!(head.status(), StatusCode::METHOD_NOT_ALLOWED);
    assert_eq!(
        head.headers().get("allow").and_then(|v| v.to_str().ok()),
        Some("GET")
    );
    let head = call(&app, Method::HEAD, "/api/v1/watch/next", Some(&prober)).await;
    assert_eq!(head.status(), StatusCode::METHOD_NOT_ALLOWED);
    let next: Value = app.get_json("/api/v1/tasks/next", Some(&labeller)).await;
    assert_eq!(next["id"], task.0, "{next}");

    // A full last page ends the walk: no cursor to an empty page.
    for (trainer, task) in [(&labeller, task), (&prober, app.seed_pair(3.0, 1.0).await)] {
        if trainer == &prober {
            let next: Value = app.get_json("/api/v1/tasks/next", Some(trainer)).await;
            assert_eq!(next["id"], task.0);
        }
        let labelled = app
            .post_json(
                &format!("/api/v1/tasks/{}/label", task.0),
                Some(trainer),
                &json!({"choice": "left"}),
            )
            .await;
        assert_eq!(labelled.status(), StatusCode::CREATED);
    }
    let page: Value = app
        .get_json("/api/v1/experiments/1/labels?limit=2", Some(ADMIN_TOKEN))
        .await;
    assert_eq!(page["labels"].as_array().map(Vec::len), Some(2));
    assert!(page["next_cursor"].is_null(), "{page}");
    let page: Value = app
        .get_json("/api/v1/experiments/1/labels?limit=1", Some(ADMIN_TOKEN))
        .await;
    assert!(page["next_cursor"].is_i64(), "{page}");

    // Pause's optional body: none, JSON null, or JSON under any content type (`curl -d`
    // sends a form's), and the document says so.
    let me: Value = app.get_json("/api/v1/me", Some(&prober)).await;
    let pause = format!("{}/api/v1/trainers/{}/pause", app.url, me["id"]);
    let bodyless = app
        .http
        .post(&pause)
        .bearer_auth(ADMIN_TOKEN)
        .send()
        .await
        .expect("sent");
    assert_eq!(bodyless.status(), StatusCode::OK);
    for (content_type, body) in [
        (
            "application/x-www-form-urlencoded",
            "{\"reason\": \"spam\"}",
        ),
        ("application/json", "null"),
    ] {
        let sent = app
            .http
            .post(&pause)
            .bearer_auth(ADMIN_TOKEN)
            .header("content-type", content_type)
            .body(body)
            .send()
            .await
            .expect("sent");
        assert_eq!(sent.status(), StatusCode::OK, "{content_type} {body}");
    }
    let changes: Value = app
        .get_json(
            &format!("/api/v1/trainers/{}/status-changes", me["id"]),
            Some(ADMIN_TOKEN),
        )
        .await;
    assert!(changes.to_string().contains("spam"), "{changes}");
    let pause_op = &doc["paths"]["/api/v1/trainers/{id}/pause"]["post"];
    assert_ne!(
        pause_op["requestBody"]["required"],
        json!(true),
        "{pause_op}"
    );
    assert!(pause_op["responses"]["415"].is_null(), "{pause_op}");
    let create_op = &doc["paths"]["/api/v1/experiments"]["post"];
    assert!(create_op["responses"]["415"].is_object(), "{create_op}");
}

#[tokio::test]
async fn unknown_routes_and_methods_get_json_errors_that_say_so() {
    let app = TestApp::spawn().await;
    let response = app.get("/api/v1/no-such-thing", Some(ADMIN_TOKEN)).await;
    assert_eq!(response.status(), StatusCode::NOT_FOUND);
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["error"]["code"], "no_route");
    assert!(body["error"]["message"]
        .as_str()
        .unwrap()
        .contains("/api/v1/no-such-thing"));

    let response = call(
        &app,
        Method::DELETE,
        "/api/v1/experiments",
        Some(ADMIN_TOKEN),
    )
    .await;
    assert_eq!(response.status(), StatusCode::METHOD_NOT_ALLOWED);
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["error"]["code"], "method_not_allowed");

    // An unknown id on a real route is the route's own 404.
    let body: Value = app.get_json("/api/v1/experiments/999", None).await;
    assert_eq!(body["error"]["code"], "not_found");
}

#[tokio::test]
async fn a_trainer_token_gets_403_on_every_admin_route() {
    let app = TestApp::spawn().await;
    let trainer = app.new_trainer("t").await;
    let doc = document(&app).await;
    let (admin_ops, other_ops): (Vec<_>, Vec<_>) = operations(&doc)
        .into_iter()
        .partition(|(_, _, tags)| tags.iter().any(|t| t == "admin" || t == "client"));
    // The tag is what this test goes by, so it must be right the other way too.
    for (method, template, tags) in &other_ops {
        let path = concrete(template);
        let response = call(&app, method.clone(), &path, Some(&trainer)).await;
        assert_ne!(
            response.status(),
            StatusCode::FORBIDDEN,
            "{method} {path} refuses trainers but is not tagged admin or client"
        );
        // Trainer routes act as someone: a stranger without a token is told to sign in.
        if tags.iter().any(|t| t == "trainer") {
            let anonymous = call(&app, method.clone(), &path, None).await;
            assert_eq!(
                anonymous.status(),
                StatusCode::UNAUTHORIZED,
                "{method} {path} answers strangers"
            );
        }
    }
    assert!(
        admin_ops.len() >= 18,
        "only {} admin operations",
        admin_ops.len()
    );
    for (method, template, _) in admin_ops {
        let path = concrete(&template);
        let response = app
            .http
            .request(method.clone(), format!("{}{path}", app.url))
            .bearer_auth(&trainer)
            .json(&json!({}))
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), StatusCode::FORBIDDEN, "{method} {path}");
        let body: Value = response.json().await.unwrap();
        assert_eq!(body["error"]["code"], "forbidden", "{method} {path}");
        let anonymous = call(&app, method.clone(), &path, None).await;
        assert_eq!(
            anonymous.status(),
            StatusCode::UNAUTHORIZED,
            "{method} {path}"
        );
    }
}

#[tokio::test]
async fn an_admin_creates_pauses_and_resumes_an_experiment() {
    let app = TestApp::spawn().await;
    let created = app
        .post_json(
            "/api/v1/experiments",
            Some(ADMIN_TOKEN),
            &json!({"name": "crowd-1", "env": "pendulum", "config": {"redundancy": 2}}),
        )
        .await;
    assert_eq!(created.status(), StatusCode::CREATED);
    let location = created.headers()["location"].to_str().unwrap().to_string();
    let body: Value = created.json().await.unwrap();
    assert_eq!(location, format!("/api/v1/experiments/{}", body["id"]));
    assert_eq!(body["name"], "crowd-1");
    assert_eq!(body["env"], "pendulum");
    assert_eq!(body["status"], "running");
    assert_eq!(body["config"]["redundancy"], 2);
    let id = body["id"].as_i64().unwrap();

    let again = app
        .post_json(
            "/api/v1/experiments",
            Some(ADMIN_TOKEN),
            &json!({"name": "crowd-1", "env": "pendulum"}),
        )
        .await;
    assert_eq!(again.status(), StatusCode::CONFLICT);
    let bad_env = app
        .post_json(
            "/api/v1/experiments",
            Some(ADMIN_TOKEN),
            &json!({"name": "x", "env": "no-such-env"}),
        )
        .await;
    assert_eq!(bad_env.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let body: Value = bad_env.json().await.unwrap();
    assert!(
        body["error"]["message"].as_str().unwrap().contains("env"),
        "{body}"
    );
    let unknown_field = app
        .post_json(
            "/api/v1/experiments",
            Some(ADMIN_TOKEN),
            &json!({"name": "y", "env": "cartpole", "colour": "red"}),
        )
        .await;
    assert_eq!(unknown_field.status(), StatusCode::UNPROCESSABLE_ENTITY);
    // PPO settings are checked against the environment before anything is stored.
    for (ppo, named) in [
        (json!({"learning_rat": 1e-3}), "learning_rat"),
        (json!({"num_envs": 0}), "num_envs"),
        (json!({"gamma": "high"}), "wrong type"),
    ] {
        refused_naming(&app, "pendulum", json!({"ppo": ppo}), named).await;
    }
    // So are the reward model's, for every environment.
    for (env, reward, named) in [
        ("pendulum", json!({"members": 0}), "members must be 1-16"),
        ("external", json!({"use_action": false}), "use_action"),
    ] {
        refused_naming(&app, env, json!({"reward": reward}), named).await;
    }
    // And the evaluative settings, each with the field it got wrong.
    for (evaluative, named) in [
        (
            json!({"eval_every_presses": 0}),
            "eval_every_presses must be",
        ),
        (
            json!({"refit_every_presses": 0}),
            "refit_every_presses must be",
        ),
        (json!({"watch_ahead": 50}), "watch_ahead must be"),
        (json!({"credit_from_s": 0.1}), "credit_to_s < credit_from_s"),
        (json!({"eval_every_press": 10}), "eval_every_press"),
    ] {
        let config = json!({"feedback": "evaluative", "evaluative": evaluative});
        refused_naming(&app, "cartpole", config, named).await;
    }
    // Quotas count what the experiment's trainers do: labels of pairs, or time watched.
    for (config, named) in [
        (
            json!({"feedback": "evaluative", "quota": 10}),
            "set watch_quota_seconds",
        ),
        (
            json!({"feedback": "pairs", "watch_quota_seconds": 60}),
            "set quota (labels) instead",
        ),
        (
            json!({"feedback": "both", "watch_quota_seconds": 0.5}),
            "watch_quota_seconds must be 1-86400",
        ),
        // Rules that use Ĥ only to choose actions need a reward for PPO besides presses.
        (
            json!({"feedback": "evaluative", "evaluative": {"combination": {"rule": "action_biasing"}}}),
            "uses Ĥ only to choose the actions",
        ),
        // Counts past SQLite's integers read as negative once stored.
        (
            json!({"total_labels": 10_000_000_000u64}),
            "total_labels must be 1-1000000000",
        ),
        (
            json!({"total_timesteps": u64::MAX}),
            "total_timesteps must be 1-1000000000 when set",
        ),
    ] {
        refused_naming(&app, "cartpole", config, named).await;
    }
    // Rules on a distribution over discrete actions, on a task with continuous ones, are
    // refused at creation (the experiment used to fail at its first step, for good).
    for (env, rule) in [
        (
            "pendulum",
            json!({"rule": "policy_shaping", "consistency": 0.8}),
        ),
        ("hopper", json!({"rule": "action_biasing"})),
    ] {
        let config = json!({"feedback": "both", "evaluative": {"combination": rule}});
        refused_naming(&app, env, config, "needs discrete actions").await;
    }
    let tuned: Value = app
        .post_json(
            "/api/v1/experiments",
            Some(ADMIN_TOKEN),
            &json!({"name": "z", "env": "pendulum", "config": {
                "ppo": {"learning_rate": 3e-4},
                "reward": {"use_actions": false},
            }}),
        )
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(tuned["config"]["ppo"]["learning_rate"], 3e-4, "{tuned}");
    assert_eq!(tuned["config"]["reward"]["use_actions"], false, "{tuned}");
    let not_json = app
        .post_raw(
            "/api/v1/experiments",
            ADMIN_TOKEN,
            Some("application/json"),
            "{".into(),
        )
        .await;
    assert_eq!(not_json.status(), StatusCode::BAD_REQUEST);

    let paused: Value = app
        .post_json(
            &format!("/api/v1/experiments/{id}/pause"),
            Some(ADMIN_TOKEN),
            &json!({}),
        )
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(paused["status"], "paused");
    let resumed: Value = app
        .post_json(
            &format!("/api/v1/experiments/{id}/resume"),
            Some(ADMIN_TOKEN),
            &json!({}),
        )
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(resumed["status"], "running");
    let missing = app
        .post_json(
            "/api/v1/experiments/999/pause",
            Some(ADMIN_TOKEN),
            &json!({}),
        )
        .await;
    assert_eq!(missing.status(), StatusCode::NOT_FOUND);
}

/// Stores a label by `trainer` (a token) on `task`, through the API.
/// Creating an experiment on `env` with `config` is refused with a 422 whose message
/// contains `named`.
async fn refused_naming(app: &TestApp, env: &str, config: Value, named: &str) {
    let refused = app
        .post_json(
            "/api/v1/experiments",
            Some(ADMIN_TOKEN),
            &json!({"name": "z", "env": env, "config": config}),
        )
        .await;
    assert_eq!(
        refused.status(),
        StatusCode::UNPROCESSABLE_ENTITY,
        "{config}"
    );
    let body: Value = refused.json().await.unwrap();
    let message = body["error"]["message"].as_str().unwrap();
    assert!(message.contains(named), "{config}: {message}");
}

async fn label(app: &TestApp, trainer: &str, task: i64, choice: &str) {
    let response = app
        .post_json(
            &format!("/api/v1/tasks/{task}/label"),
            Some(trainer),
            &json!({"choice": choice, "response_ms": 1200}),
        )
        .await;
    assert_eq!(response.status(), StatusCode::CREATED);
}

async fn labels_page(app: &TestApp, query: &str) -> Value {
    let response = app
        .get(
            &format!("/api/v1/experiments/1/labels{query}"),
            Some(ADMIN_TOKEN),
        )
        .await;
    assert_eq!(response.status(), StatusCode::OK, "{query}");
    response.json().await.unwrap()
}

#[tokio::test]
async fn labels_are_cursor_paged_without_gaps_or_repeats_while_new_ones_arrive() {
    let app = TestApp::spawn().await;
    let trainer = app.new_trainer("t").await;
    let mut tasks = Vec::new();
    for i in 0..7 {
        tasks.push(app.seed_pair(i as f64, 10.0 - i as f64).await.0);
    }
    for &task in &tasks[..5] {
        label(&app, &trainer, task, "left").await;
    }

    let first = labels_page(&app, "?limit=2").await;
    let labels = first["labels"].as_array().unwrap();
    assert_eq!(labels.len(), 2);
    let l = &labels[0];
    for key in [
        "id",
        "task_id",
        "trainer_id",
        "choice",
        "left_segment_id",
        "right_segment_id",
        "response_ms",
        "created_at_ms",
        "left_true_return",
        "right_true_return",
    ] {
        assert!(l.get(key).is_some(), "missing {key} in {l}");
    }
    assert_eq!(l["choice"], "left");
    assert_eq!(l["left_true_return"], 0.0);
    assert_eq!(l["right_true_return"], 10.0);

    // Labels written between pages appear on later pages, none twice.
    let mut seen: Vec<i64> = labels.iter().map(|l| l["id"].as_i64().unwrap()).collect();
    let mut cursor = first["next_cursor"]
        .as_i64()
        .expect("a full page has a cursor");
    for &task in &tasks[5..] {
        label(&app, &trainer, task, "right").await;
    }
    loop {
        let page = labels_page(&app, &format!("?after={cursor}&limit=2")).await;
        seen.extend(
            page["labels"]
                .as_array()
                .unwrap()
                .iter()
                .map(|l| l["id"].as_i64().unwrap()),
        );
        match page["next_cursor"].as_i64() {
            Some(next) => cursor = next,
            None => break,
        }
    }
    assert_eq!(seen.len(), 7, "{seen:?}");
    assert!(seen.windows(2).all(|w| w[0] < w[1]), "{seen:?}");

    for bad in [
        "?limit=0",
        "?limit=1001",
        "?after=-1",
        "?after=abc",
        "?colour=red",
    ] {
        let response = app
            .get(
                &format!("/api/v1/experiments/1/labels{bad}"),
                Some(ADMIN_TOKEN),
            )
            .await;
        assert_eq!(response.status(), StatusCode::BAD_REQUEST, "{bad}");
        let body: Value = response.json().await.unwrap();
        assert!(!body["error"]["message"].as_str().unwrap().is_empty());
    }
    let none = app
        .get("/api/v1/experiments/42/labels", Some(ADMIN_TOKEN))
        .await;
    assert_eq!(none.status(), StatusCode::NOT_FOUND);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn paging_while_many_trainers_label_at_once_sees_every_label_exactly_once() {
    // 160 labels: more than the default experiment's budget of 100.
    let app = std::sync::Arc::new(
        TestApp::spawn_with(|c| c.default_experiment.total_labels = None).await,
    );
    let mut tasks = Vec::new();
    for i in 0..40 {
        // Four labels wanted per pair: one from each of the four trainers below.
        tasks.push(app.seed_pair_wanting(i as f64, 1.0, 4).await.0);
    }
    let mut trainers = Vec::new();
    for i in 0..4 {
        trainers.push(app.new_trainer(&format!("t{i}")).await);
    }
    let writers: Vec<_> = trainers
        .into_iter()
        .map(|token| {
            let app = app.clone();
            let tasks = tasks.clone();
            tokio::spawn(async move {
                for task in tasks {
                    label(&app, &token, task, "left").await;
                }
            })
        })
        .collect();
    let mut seen = Vec::new();
    let mut cursor = 0;
    let mut writing = true;
    while writing {
        writing = !writers.iter().all(|w| w.is_finished());
        // Follow the stream: page to the end, then poll again from the last id seen.
        loop {
            let page = labels_page(&app, &format!("?after={cursor}&limit=7")).await;
            let ids: Vec<i64> = page["labels"]
                .as_array()
                .unwrap()
                .iter()
                .map(|l| l["id"].as_i64().unwrap())
                .collect();
            if let Some(last) = ids.last() {
                cursor = *last;
            }
            seen.extend(ids);
            if page["next_cursor"].is_null() {
                break;
            }
        }
    }
    for w in writers {
        w.await.unwrap();
    }
    let total = app.store().count_labels(ExperimentId(1)).await.unwrap();
    assert_eq!(total, 160);
    let mut unique = seen.clone();
    unique.sort_unstable();
    unique.dedup();
    assert_eq!(unique.len(), seen.len(), "a label was paged twice");
    assert_eq!(seen.len() as i64, total, "a label was skipped");
    assert!(seen.windows(2).all(|w| w[0] < w[1]));
}

#[tokio::test]
async fn a_metric_series_has_steps_values_and_times_and_a_missing_name_lists_the_known_ones() {
    let app = TestApp::spawn().await;
    let store = app.store();
    for (steps, value) in [(100, 1.0), (200, 2.5), (300, 4.0)] {
        store
            .record_metric(ExperimentId(1), steps, "mean_true_return", value)
            .await
            .unwrap();
    }
    let response = app
        .get(
            "/api/v1/experiments/1/metrics?name=mean_true_return",
            Some(ADMIN_TOKEN),
        )
        .await;
    assert_eq!(response.status(), StatusCode::OK);
    let body: Value = response.json().await.unwrap();
    let points = body["points"].as_array().unwrap();
    assert_eq!(points.len(), 3);
    assert_eq!(points[0]["env_steps"], 100);
    assert_eq!(points[2]["value"], 4.0);
    assert!(points[0]["t"].as_i64().unwrap() > 0);

    let last_two: Value = app
        .get_json(
            "/api/v1/experiments/1/metrics?name=mean_true_return&limit=2",
            Some(ADMIN_TOKEN),
        )
        .await;
    assert_eq!(last_two["points"][0]["env_steps"], 200);

    // A series without points yet is empty, so clients can poll from the start.
    let empty = app
        .get(
            "/api/v1/experiments/1/metrics?name=reward_val_accuracy",
            Some(ADMIN_TOKEN),
        )
        .await;
    assert_eq!(empty.status(), StatusCode::OK);
    let body: Value = empty.json().await.unwrap();
    assert_eq!(body["points"], json!([]));

    // Without a name the answer lists the series there are.
    let nameless = app
        .get("/api/v1/experiments/1/metrics", Some(ADMIN_TOKEN))
        .await;
    assert_eq!(nameless.status(), StatusCode::BAD_REQUEST);
    let body: Value = nameless.json().await.unwrap();
    assert!(body["error"]["message"]
        .as_str()
        .unwrap()
        .contains("mean_true_return"));
    for bad in ["?name=a%20b", "?name=x&limit=0", "?name=x&limit=10001"] {
        let response = app
            .get(
                &format!("/api/v1/experiments/1/metrics{bad}"),
                Some(ADMIN_TOKEN),
            )
            .await;
        assert_eq!(response.status(), StatusCode::BAD_REQUEST, "{bad}");
    }
}

#[tokio::test]
async fn models_are_404_until_saved_then_download_as_safetensors_with_a_description() {
    let app = TestApp::spawn().await;
    for path in ["reward-model", "reward-model.json", "policy", "policy.json"] {
        let response = app
            .get(&format!("/api/v1/experiments/1/{path}"), Some(ADMIN_TOKEN))
            .await;
        assert_eq!(response.status(), StatusCode::NOT_FOUND, "{path}");
        let body: Value = response.json().await.unwrap();
        assert!(
            body["error"]["message"].as_str().unwrap().contains("yet"),
            "{body}"
        );
    }

    let env = clicker::sim::make("cartpole").unwrap();
    let reward = clicker::learn::RewardEnsemble::new(
        env.observation_dim(),
        &env.action_space(),
        clicker::learn::RewardConfig::default(),
        0,
    )
    .unwrap()
    .to_bytes()
    .unwrap();
    let policy = clicker::learn::Ppo::new(
        env.observation_dim(),
        env.action_space(),
        clicker::learn::PpoConfig::default(),
        0,
    )
    .unwrap()
    .to_bytes()
    .unwrap();
    let store = app.store();
    store
        .save_model(
            ExperimentId(1),
            ModelKind::Reward,
            3,
            &reward,
            r#"{"val_accuracy":0.9}"#,
            5,
        )
        .await
        .unwrap();
    store
        .save_model(ExperimentId(1), ModelKind::Checkpoint, 7, &policy, "{}", 5)
        .await
        .unwrap();

    let download = app
        .get("/api/v1/experiments/1/reward-model", Some(ADMIN_TOKEN))
        .await;
    assert_eq!(download.status(), StatusCode::OK);
    assert_eq!(
        download.headers()["content-type"],
        "application/octet-stream"
    );
    let disposition = download.headers()["content-disposition"]
        .to_str()
        .unwrap()
        .to_string();
    assert!(disposition.starts_with("attachment;"), "{disposition}");
    assert!(disposition.contains("v3.safetensors"), "{disposition}");
    assert_eq!(download.bytes().await.unwrap().as_ref(), reward.as_slice());

    let described: Value = app
        .get_json("/api/v1/experiments/1/reward-model.json", Some(ADMIN_TOKEN))
        .await;
    assert_eq!(described["version"], 3);
    assert_eq!(described["env"], "cartpole");
    assert_eq!(described["observation_dim"], 4);
    assert_eq!(described["action_space"]["kind"], "discrete");
    // Cartpole's r̂ is of the observation only (learn::defaults).
    assert_eq!(described["inputs"], "observation");
    assert_eq!(
        described["ensemble_size"].as_u64().unwrap() as usize,
        clicker::learn::RewardConfig::default().members
    );
    assert_eq!(described["metrics"]["val_accuracy"], 0.9);
    let norm: Vec<&str> = described["normalisation"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_str)
        .collect();
    assert!(
        norm.contains(&"input_mean") && norm.contains(&"norm_std"),
        "{norm:?}"
    );
    let tensors = described["tensors"].as_array().unwrap();
    assert!(tensors
        .iter()
        .all(|t| t["dtype"] == "F32" && t["shape"].is_array()));
    assert!(tensors
        .iter()
        .any(|t| t["name"].as_str().unwrap().starts_with("member0.")));

    let policy_json: Value = app
        .get_json("/api/v1/experiments/1/policy.json", Some(ADMIN_TOKEN))
        .await;
    assert_eq!(policy_json["version"], 7);
    assert_eq!(policy_json["inputs"], "observation");
    assert!(policy_json["normalisation"]
        .as_array()
        .unwrap()
        .iter()
        .any(|n| n == "obs_norm.mean"));
    let policy_bytes = app
        .get("/api/v1/experiments/1/policy", Some(ADMIN_TOKEN))
        .await
        .bytes()
        .await
        .unwrap();
    assert_eq!(policy_bytes.as_ref(), policy.as_slice());
}

#[tokio::test]
async fn an_admin_invites_lists_and_revokes_with_an_absolute_join_url() {
    let app = TestApp::spawn().await;
    let created = app
        .post_json(
            "/api/v1/experiments/1/invites",
            Some(ADMIN_TOKEN),
            &json!({"max_uses": 1, "expires_in_hours": 24, "note": "pilot"}),
        )
        .await;
    assert_eq!(created.status(), StatusCode::CREATED);
    let body: Value = created.json().await.unwrap();
    let code = body["code"].as_str().unwrap();
    assert_eq!(body["url"], format!("{}/join/{code}", app.url));
    assert_eq!(body["invite"]["max_uses"], 1);
    assert_eq!(body["invite"]["note"], "pilot");
    assert!(
        !body["invite"].to_string().contains(code),
        "the code is stored hashed only"
    );
    let id = body["invite"]["id"].as_i64().unwrap();

    let bad = app
        .post_json(
            "/api/v1/experiments/1/invites",
            Some(ADMIN_TOKEN),
            &json!({"max_uses": 0}),
        )
        .await;
    assert_eq!(bad.status(), StatusCode::UNPROCESSABLE_ENTITY);

    let revoked = app
        .post_json(
            &format!("/api/v1/invites/{id}/revoke"),
            Some(ADMIN_TOKEN),
            &json!({}),
        )
        .await;
    assert_eq!(revoked.status(), StatusCode::OK);
    let listed: Value = app
        .get_json("/api/v1/experiments/1/invites", Some(ADMIN_TOKEN))
        .await;
    let invites = listed["invites"].as_array().unwrap();
    assert_eq!(invites.len(), 1);
    assert_eq!(invites[0]["revoked"], true);
    let unknown = app
        .post_json("/api/v1/invites/999/revoke", Some(ADMIN_TOKEN), &json!({}))
        .await;
    assert_eq!(unknown.status(), StatusCode::NOT_FOUND);
}

#[tokio::test]
async fn an_admin_lists_trainers_with_label_counts_and_pauses_and_resumes_them() {
    let app = TestApp::spawn().await;
    let trainer = app.new_trainer("alice").await;
    let task = app.seed_pair(1.0, 2.0).await;
    label(&app, &trainer, task.0, "right").await;

    let listed: Value = app.get_json("/api/v1/trainers", Some(ADMIN_TOKEN)).await;
    let alice = listed["trainers"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["display_name"] == "alice")
        .expect("alice listed")
        .clone();
    assert_eq!(alice["labels"], 1);
    assert_eq!(alice["status"], "active");
    for key in ["platform", "external_id", "created_at_ms"] {
        assert!(alice.get(key).is_some(), "missing {key}");
    }
    let id = alice["id"].as_i64().unwrap();
    // A page at a time, oldest first.
    app.new_trainer("bob").await;
    app.new_trainer("carol").await;
    let first: Value = app
        .get_json("/api/v1/trainers?limit=2", Some(ADMIN_TOKEN))
        .await;
    let names = |page: &Value| -> Vec<String> {
        page["trainers"]
            .as_array()
            .unwrap()
            .iter()
            .map(|t| t["display_name"].as_str().unwrap().to_string())
            .collect()
    };
    assert_eq!(names(&first), ["alice", "bob"]);
    assert_eq!(
        (&first["total"], &first["next_offset"]),
        (&json!(3), &json!(2))
    );
    let last: Value = app
        .get_json("/api/v1/trainers?offset=2&limit=2", Some(ADMIN_TOKEN))
        .await;
    assert_eq!(names(&last), ["carol"]);
    assert!(last["next_offset"].is_null());
    for bad in ["limit=0", "limit=5001", "offset=-1", "page=2"] {
        let refused = app
            .get(&format!("/api/v1/trainers?{bad}"), Some(ADMIN_TOKEN))
            .await;
        assert_eq!(refused.status(), StatusCode::BAD_REQUEST, "{bad}");
    }

    let paused = app
        .post_json(
            &format!("/api/v1/trainers/{id}/pause"),
            Some(ADMIN_TOKEN),
            &json!({"reason": "gold accuracy 20 %"}),
        )
        .await;
    assert_eq!(paused.status(), StatusCode::OK);
    let listed: Value = app.get_json("/api/v1/trainers", Some(ADMIN_TOKEN)).await;
    let alice = &listed["trainers"].as_array().unwrap()[0];
    assert_eq!(alice["status"], "paused");
    assert_eq!(alice["status_reason"], "gold accuracy 20 %");

    // No body at all is fine for resume.
    let resumed = app
        .http
        .post(format!("{}/api/v1/trainers/{id}/resume", app.url))
        .bearer_auth(ADMIN_TOKEN)
        .send()
        .await
        .unwrap();
    assert_eq!(resumed.status(), StatusCode::OK);
    let body: Value = resumed.json().await.unwrap();
    assert_eq!(body["status"], "active");
    // The resume cleared the reason on the trainer; the history keeps both changes.
    let history: Value = app
        .get_json(
            &format!("/api/v1/trainers/{id}/status-changes"),
            Some(ADMIN_TOKEN),
        )
        .await;
    assert_eq!(history["trainer_id"], id);
    let changes = history["changes"].as_array().expect("changes");
    let summary: Vec<(&str, &str, &str, bool)> = changes
        .iter()
        .map(|c| {
            (
                c["status"].as_str().unwrap(),
                c["reason"].as_str().unwrap_or("-"),
                c["changed_by"].as_str().unwrap(),
                c["experiment_id"].is_null(),
            )
        })
        .collect();
    assert_eq!(
        summary,
        [
            ("paused", "gold accuracy 20 %", "admin", true),
            ("active", "-", "admin", true)
        ]
    );
    assert!(changes[0]["created_at_ms"].as_i64().unwrap() > 1_600_000_000_000);
    let unknown = app
        .get("/api/v1/trainers/999/status-changes", Some(ADMIN_TOKEN))
        .await;
    assert_eq!(unknown.status(), StatusCode::NOT_FOUND);

    let bad = app
        .post_raw(
            &format!("/api/v1/trainers/{id}/pause"),
            ADMIN_TOKEN,
            Some("application/json"),
            "{oops".into(),
        )
        .await;
    assert_eq!(bad.status(), StatusCode::BAD_REQUEST);
    let wrong_field = app
        .post_json(
            &format!("/api/v1/trainers/{id}/pause"),
            Some(ADMIN_TOKEN),
            &json!({"why": 1}),
        )
        .await;
    assert_eq!(wrong_field.status(), StatusCode::UNPROCESSABLE_ENTITY);
    let unknown = app
        .post_json("/api/v1/trainers/999/pause", Some(ADMIN_TOKEN), &json!({}))
        .await;
    assert_eq!(unknown.status(), StatusCode::NOT_FOUND);
}

/// A parsed sample line: name, labels, value.
fn parse_sample(line: &str) -> (String, String, f64) {
    let (series, value) = line.rsplit_once(' ').expect("name and value");
    let value: f64 = match value {
        "+Inf" => f64::INFINITY,
        v => v
            .parse()
            .unwrap_or_else(|_| panic!("bad value in {line:?}")),
    };
    let (name, labels) = match series.split_once('{') {
        Some((name, rest)) => (name, rest.strip_suffix('}').expect("closing brace")),
        None => (series, ""),
    };
    assert!(
        !name.is_empty()
            && name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == ':'),
        "bad metric name in {line:?}"
    );
    (name.to_string(), labels.to_string(), value)
}

/// The value of the sample `name{labels}` where every one of `must` is among the labels.
fn sample(text: &str, name: &str, must: &[&str]) -> Option<f64> {
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
        .map(parse_sample)
        .find(|(n, labels, _)| n == name && must.iter().all(|m| labels.contains(m)))
        .map(|(_, _, v)| v)
}

async fn scrape(app: &TestApp) -> String {
    let response = app.get("/metrics", None).await;
    assert_eq!(response.status(), StatusCode::OK);
    assert!(response.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/plain; version=0.0.4"));
    response.text().await.unwrap()
}

#[tokio::test]
async fn metrics_are_prometheus_text_and_counts_move() {
    let app = TestApp::spawn().await;
    let trainer = app.new_trainer("t").await;
    let task = app.seed_pair(1.0, 2.0).await;
    app.get("/api/v1/tasks/next", Some(&trainer)).await;
    let text = scrape(&app).await;

    // Every sample belongs to a family announced by HELP and TYPE before it.
    let mut announced = std::collections::HashMap::new();
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("# HELP ") {
            let name = rest.split(' ').next().unwrap();
            announced.entry(name.to_string()).or_insert((true, None));
        } else if let Some(rest) = line.strip_prefix("# TYPE ") {
            let (name, kind) = rest.split_once(' ').unwrap();
            assert!(matches!(kind, "counter" | "gauge" | "histogram"), "{line}");
            announced.get_mut(name).expect("HELP before TYPE").1 = Some(kind.to_string());
        } else if !line.is_empty() {
            let (name, _, _) = parse_sample(line);
            let family = ["_bucket", "_sum", "_count"]
                .iter()
                .find_map(|s| name.strip_suffix(s).filter(|f| announced.contains_key(*f)))
                .unwrap_or(&name);
            assert!(
                announced
                    .get(family)
                    .is_some_and(|(_, kind)| kind.is_some()),
                "{name} has no HELP/TYPE"
            );
        }
    }
    for family in [
        "clicker_labels_total",
        "clicker_presses_total",
        "clicker_tasks_open",
        "clicker_leases_active",
        "clicker_env_steps",
        "clicker_policy_version",
        "clicker_reward_model_version",
        "clicker_experiment_status",
        "clicker_http_requests_total",
        "clicker_http_request_duration_seconds",
    ] {
        assert!(announced.contains_key(family), "{family} missing");
    }
    let default = "experiment=\"1\"";
    assert_eq!(sample(&text, "clicker_labels_total", &[default]), Some(0.0));
    assert_eq!(
        sample(&text, "clicker_presses_total", &[default]),
        Some(0.0)
    );
    assert_eq!(sample(&text, "clicker_tasks_open", &[default]), Some(1.0));
    for (status, value) in [("running", 1.0), ("failed", 0.0)] {
        let status = format!("status=\"{status}\"");
        assert_eq!(
            sample(&text, "clicker_experiment_status", &[default, &status]),
            Some(value),
            "{status}"
        );
    }
    assert_eq!(
        sample(&text, "clicker_leases_active", &[default]),
        Some(1.0)
    );
    let route = ["route=\"/api/v1/tasks/{id}/label\"", "status=\"201\""];
    assert_eq!(sample(&text, "clicker_http_requests_total", &route), None);
    assert!(!text.contains("true_return"));

    label(&app, &trainer, task.0, "left").await;
    let text = scrape(&app).await;
    assert_eq!(sample(&text, "clicker_labels_total", &[default]), Some(1.0));
    assert_eq!(sample(&text, "clicker_tasks_open", &[default]), Some(0.0));
    assert_eq!(
        sample(&text, "clicker_leases_active", &[default]),
        Some(0.0)
    );
    assert_eq!(
        sample(&text, "clicker_http_requests_total", &route),
        Some(1.0)
    );
    let count = sample(
        &text,
        "clicker_http_request_duration_seconds_count",
        &["route=\"/api/v1/tasks/{id}/label\""],
    );
    assert_eq!(count, Some(1.0));

    // A finished experiment's open pairs are handed to nobody: its queue is empty.
    app.seed_pair(1.0, 2.0).await;
    let open = |text: &str| sample(text, "clicker_tasks_open", &[default]);
    assert_eq!(open(&scrape(&app).await), Some(1.0));
    app.store()
        .set_experiment_status(ExperimentId(1), ExperimentStatus::Finished, None)
        .await
        .unwrap();
    assert_eq!(open(&scrape(&app).await), Some(0.0));
    let experiment = app.get_json("/api/v1/experiments/1", None).await;
    assert_eq!(experiment["tasks_open"], 0, "{experiment}");
    app.store()
        .set_experiment_status(ExperimentId(1), ExperimentStatus::Running, None)
        .await
        .unwrap();

    // Answers of the outer layers count too: a body over the limit is a 413 of its route.
    let huge = "x".repeat(app.app.state.config.max_body_bytes + 1);
    let response = app
        .post_raw(
            "/api/v1/tasks/1/label",
            &trainer,
            Some("application/json"),
            huge,
        )
        .await;
    assert_eq!(response.status(), StatusCode::PAYLOAD_TOO_LARGE);
    let text = scrape(&app).await;
    let too_large = ["route=\"/api/v1/tasks/{id}/label\"", "status=\"413\""];
    assert_eq!(
        sample(&text, "clicker_http_requests_total", &too_large),
        Some(1.0)
    );

    // Raw paths never become labels: ids stay in the template, unknown paths are one value.
    app.get("/api/v1/experiments/12345", None).await;
    app.get("/nowhere/else", None).await;
    let text = scrape(&app).await;
    assert!(!text.contains("/12345"));
    assert!(!text.contains("nowhere"));
    assert!(sample(
        &text,
        "clicker_http_requests_total",
        &["route=\"unmatched\""]
    )
    .is_some());
}

#[tokio::test]
async fn the_store_pages_labels_with_the_true_returns_of_both_segments() {
    let app = TestApp::spawn().await;
    let task = app.seed_pair(3.0, 8.0).await;
    let trainer = app
        .store()
        .create_trainer("direct", clicker::store::Role::Trainer, "hash-direct")
        .await
        .unwrap();
    app.store()
        .insert_label(&NewLabel {
            task,
            trainer,
            choice: Choice::Right,
            response_ms: None,
            idempotency_key: None,
            playback: Default::default(),
        })
        .await
        .unwrap();
    let rows = app
        .store()
        .labels_with_truth_after(ExperimentId(1), 0, 10)
        .await
        .unwrap();
    assert_eq!(rows.len(), 1);
    assert_eq!(rows[0].env_id, "cartpole");
    assert_eq!(
        (rows[0].left_true_return, rows[0].right_true_return),
        (Some(3.0), Some(8.0))
    );
}

fn rust_files(dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("read dir").flatten() {
        let path = entry.path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

#[test]
fn no_api_route_is_registered_outside_the_openapi_router() {
    // A route added with axum's own Router::route would be served but missing from the
    // document; routes!() on an OpenApiRouter (http::openapi::api_router) documents it.
    let mut files = Vec::new();
    rust_files(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src"),
        &mut files,
    );
    let mut offenders = Vec::new();
    for file in files {
        let text = std::fs::read_to_string(&file).expect("source");
        for (n, line) in text.lines().enumerate() {
            let squeezed: String = line.chars().filter(|c| !c.is_whitespace()).collect();
            let plain = [
                ".route(\"/api",
                ".route(\"/healthz",
                ".route(\"/metrics",
                ".nest(\"/api",
            ];
            if plain.iter().any(|p| squeezed.contains(p)) {
                offenders.push(format!("{}:{}: {}", file.display(), n + 1, line.trim()));
            }
        }
    }
    assert!(
        offenders.is_empty(),
        "register these with routes!() on an OpenApiRouter:\n{}",
        offenders.join("\n")
    );
}

#[tokio::test]
async fn an_admin_changes_the_quota_and_code_of_a_running_experiment_and_trainers_meet_them_next() {
    let app = TestApp::spawn().await;
    let patch = |body: Value| {
        let app = &app;
        async move { app.patch_json("/api/v1/experiments/1", &body).await }
    };
    let changed = patch(json!({"quota": 1, "completion_code": "FIRST-1"})).await;
    assert_eq!(changed.status(), StatusCode::OK);
    let experiment: Value = changed.json().await.unwrap();
    assert_eq!(experiment["config"]["quota"], 1);
    assert_eq!(experiment["config"]["completion_code"], "FIRST-1");
    // What is left out stays as it was.
    assert_eq!(experiment["config"]["redundancy"], 1);

    let trainer = app.new_trainer("Ada").await;
    let first = app.seed_pair(1.0, 5.0).await;
    app.seed_pair(2.0, 3.0).await;
    label(&app, &trainer, first.0, "right").await;
    let next = app.get("/api/v1/tasks/next", Some(&trainer)).await;
    assert_eq!(next.status(), StatusCode::NO_CONTENT, "at the quota of 1");
    assert!(next.headers().contains_key("x-clicker-done"));

    // Raised: the same trainer gets the next pair at once.
    assert_eq!(patch(json!({"quota": 2})).await.status(), StatusCode::OK);
    let next = app.get("/api/v1/tasks/next", Some(&trainer)).await;
    assert_eq!(next.status(), StatusCode::OK, "below the raised quota");

    // null clears; out of range, a setting the worker reads, and the wrong feedback kind
    // are refused with what was wrong, and change nothing.
    let cleared: Value = patch(json!({"completion_code": null}))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(cleared["config"]["completion_code"], Value::Null);
    assert_eq!(cleared["config"]["quota"], 2);
    let written: Value = patch(json!({"instructions": "Pick the upright pole."}))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(written["config"]["instructions"], "Pick the upright pole.");
    assert_eq!(written["config"]["total_labels"], 100);
    let cleared = patch(json!({"instructions": null, "total_labels": null})).await;
    assert_eq!(cleared.status(), StatusCode::OK);
    let cleared: Value = cleared.json().await.unwrap();
    assert_eq!(cleared["config"]["instructions"], "");
    assert_eq!(
        cleared["config"]["total_labels"],
        Value::Null,
        "no budget: labels until stopped"
    );
    for (body, named) in [
        (json!({"quota": 0}), "quota must be 1-100000"),
        (
            json!({"completion_code": "no spaces"}),
            "completion_code must be",
        ),
        (json!({"seed": 7}), "unknown field `seed`"),
        (
            json!({"watch_quota_seconds": 60}),
            "watch_quota_seconds counts time watched",
        ),
        (
            json!({"pause_below_gold_accuracy": 2}),
            "pause_below_gold_accuracy must be 0-1",
        ),
        (
            json!({"total_timesteps": null}),
            "total_timesteps cannot be cleared",
        ),
        (
            json!({"min_gold_labels": null}),
            "min_gold_labels cannot be cleared",
        ),
    ] {
        let refused = patch(body.clone()).await;
        assert_eq!(refused.status(), StatusCode::UNPROCESSABLE_ENTITY, "{body}");
        let error: Value = refused.json().await.unwrap();
        let message = error["error"]["message"].as_str().unwrap();
        assert!(message.contains(named), "{body}: {message}");
    }
    let now: Value = app
        .get_json("/api/v1/experiments/1", Some(ADMIN_TOKEN))
        .await;
    assert_eq!(now["config"]["quota"], 2);
    let missing = app
        .patch_json("/api/v1/experiments/99", &json!({"quota": 3}))
        .await;
    assert_eq!(missing.status(), StatusCode::NOT_FOUND);
}

#[tokio::test]
async fn a_trainer_already_past_a_lowered_quota_completes_on_the_done_page() {
    let app = TestApp::spawn().await;
    let trainer = app.new_trainer("Ada").await;
    let task = app.seed_pair(1.0, 5.0).await;
    label(&app, &trainer, task.0, "right").await;
    let changed = app
        .patch_json(
            "/api/v1/experiments/1",
            &json!({"quota": 1, "completion_code": "LATE-1"}),
        )
        .await;
    assert_eq!(changed.status(), StatusCode::OK);
    let done = app.get("/done?experiment=1", Some(&trainer)).await;
    assert_eq!(done.status(), StatusCode::OK);
    assert!(done.text().await.unwrap().contains("LATE-1"));
    let trainers: Value = app
        .get_json("/api/v1/experiments/1/trainers", Some(ADMIN_TOKEN))
        .await;
    let completed = &trainers["trainers"][0]["completed_at_ms"];
    assert!(completed.is_i64(), "{trainers}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_finished_experiment_given_more_labels_and_steps_trains_on_to_them() {
    let app = TestApp::spawn_with(|c| {
        c.start_workers = true;
        c.default_experiment = clicker::config::ExperimentConfig {
            seed: 3,
            total_labels: Some(6),
            total_timesteps: Some(2048),
            first_fit_labels: Some(3),
            refit_every_labels: 3,
            eval_every_iterations: 2,
            eval_episodes: 1,
            final_eval_episodes: 2,
            checkpoint_every_iterations: 1,
            ..Default::default()
        };
    })
    .await;
    let trainer = app.new_trainer("Ada").await;
    let experiment = || async {
        app.get("/api/v1/experiments/1", Some(ADMIN_TOKEN))
            .await
            .json::<Value>()
            .await
            .unwrap()
    };
    // Labels every pair handed out until the experiment says no more will come.
    let label_until_closed = || async {
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(240);
        loop {
            assert!(
                std::time::Instant::now() < deadline,
                "{}",
                experiment().await
            );
            let next = app
                .get("/api/v1/tasks/next?experiment=1", Some(&trainer))
                .await;
            match next.status() {
                StatusCode::OK => {
                    let task: Value = next.json().await.unwrap();
                    label(&app, &trainer, task["id"].as_i64().unwrap(), "left").await;
                }
                StatusCode::CONFLICT => return,
                _ => tokio::time::sleep(std::time::Duration::from_millis(100)).await,
            }
        }
    };
    label_until_closed().await;
    let finished = common::eventually(
        "the experiment finished",
        std::time::Duration::from_secs(120),
        || async { Some(experiment().await).filter(|e| e["status"] == "finished") },
    )
    .await;
    assert_eq!(finished["labels"], 6);
    let steps_before = finished["env_steps"].as_i64().unwrap();

    let patch = |body: Value| {
        let app = &app;
        async move { app.patch_json("/api/v1/experiments/1", &body).await }
    };
    // A budget below what is done is refused and changes nothing.
    for (body, named) in [
        (
            json!({"total_labels": 5}),
            "fewer than the 6 labels already in",
        ),
        (json!({"total_timesteps": 100}), "env steps PPO has taken"),
    ] {
        let refused = patch(body.clone()).await;
        assert_eq!(refused.status(), StatusCode::UNPROCESSABLE_ENTITY, "{body}");
        let error: Value = refused.json().await.unwrap();
        let message = error["error"]["message"].as_str().unwrap();
        assert!(message.contains(named), "{body}: {message}");
    }
    assert_eq!(experiment().await["status"], "finished");

    let reopened = patch(json!({"total_labels": 10, "total_timesteps": 4096})).await;
    assert_eq!(reopened.status(), StatusCode::OK);
    let reopened: Value = reopened.json().await.unwrap();
    assert_eq!(reopened["status"], "running");
    assert_eq!(reopened["config"]["total_labels"], 10);
    label_until_closed().await;
    let finished = common::eventually(
        "the experiment finished again",
        std::time::Duration::from_secs(120),
        || async { Some(experiment().await).filter(|e| e["status"] == "finished") },
    )
    .await;
    assert_eq!(finished["labels"], 10);
    let steps_after = finished["env_steps"].as_i64().unwrap();
    assert!(
        steps_after >= 4096 && steps_after > steps_before,
        "{steps_before} → {steps_after}"
    );
    assert!(finished["final_mean_true_return"].is_f64(), "{finished}");
}

#[tokio::test]
async fn names_are_stored_composed_and_look_alikes_digits_alone_and_bare_marks_are_refused() {
    let app = TestApp::spawn().await;
    let create = |name: &str| {
        let body = json!({"name": name, "env": "external", "config": {"total_labels": null}});
        let app = &app;
        async move {
            let response = app
                .post_json("/api/v1/experiments", Some(ADMIN_TOKEN), &body)
                .await;
            let status = response.status();
            let body: Value = response.json().await.unwrap();
            (status, body)
        }
    };
    // Hangul typed decomposed (NFD) is stored composed, and the composed name is then taken.
    let (status, body) = create("\u{1112}\u{1161}\u{11ab} study").await;
    assert_eq!(status, StatusCode::CREATED, "{body}");
    assert_eq!(body["name"], "\u{d55c} study");
    let (status, body) = create("\u{d55c} study").await;
    assert_eq!(status, StatusCode::CONFLICT, "{body}");
    // Scripts whose letters take combining marks (a virama) are names like any other.
    for name in ["हिन्दी", "தமிழ்", "cafe\u{301}"] {
        let (status, body) = create(name).await;
        assert_eq!(status, StatusCode::CREATED, "{name}: {body}");
    }
    assert_eq!(create("Foo bar").await.0, StatusCode::CREATED);
    for alike in ["foo bar", "FOO  BAR"] {
        let (status, body) = create(alike).await;
        assert_eq!(status, StatusCode::CONFLICT, "{alike}: {body}");
        let message = body["error"]["message"].as_str().unwrap();
        assert!(
            message.contains("\"Foo bar\"") && message.contains("look"),
            "{message}"
        );
    }
    for refused in ["2", "2024", "\u{301}mark first", "a\u{202e}b"] {
        let (status, body) = create(refused).await;
        assert_eq!(
            status,
            StatusCode::UNPROCESSABLE_ENTITY,
            "{refused}: {body}"
        );
    }
    let (_, body) = create("2").await;
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("digits alone"),
        "{body}"
    );
    assert_eq!(create("study 2").await.0, StatusCode::CREATED);
}

#[tokio::test]
async fn names_notes_and_reasons_with_control_or_invisible_characters_are_refused() {
    let app = TestApp::spawn().await;
    let trainer = app
        .post_json(
            "/api/v1/trainers",
            Some(ADMIN_TOKEN),
            &json!({"display_name": "Ada"}),
        )
        .await;
    assert_eq!(trainer.status(), StatusCode::CREATED);
    let trainer: Value = trainer.json().await.unwrap();
    for (path, body, says) in [
        (
            "/api/v1/trainers".to_string(),
            json!({"display_name": "=cmd\u{0}"}),
            "U+0000",
        ),
        (
            "/api/v1/trainers".to_string(),
            json!({"display_name": "\u{200b}"}),
            "U+200B",
        ),
        (
            "/api/v1/experiments/1/invites".to_string(),
            json!({"note": "batch \u{202e}1"}),
            "U+202E",
        ),
        (
            "/api/v1/experiments/1/client-tokens".to_string(),
            json!({"note": "lab\u{1b}[31m"}),
            "U+001B",
        ),
        (
            format!("/api/v1/trainers/{}/pause", trainer["id"]),
            json!({"reason": "fake\r\nlog line"}),
            "U+000D",
        ),
    ] {
        let response = app.post_json(&path, Some(ADMIN_TOKEN), &body).await;
        assert_eq!(
            response.status(),
            StatusCode::UNPROCESSABLE_ENTITY,
            "{path} {body}"
        );
        let answer: Value = response.json().await.unwrap();
        let message = answer["error"]["message"].as_str().unwrap();
        assert!(message.contains(says), "{path}: {message}");
    }
}

/// The rules added on 25 Dec (a vocabulary's text, an update's size) apply when a study is
/// created: one stored before them keeps running and its settings can still be changed.
#[tokio::test]
async fn a_study_stored_before_todays_rules_can_still_be_changed() {
    let app = TestApp::spawn().await;
    let mut config = clicker::config::ExperimentConfig {
        feedback: clicker::config::FeedbackMode::Both,
        ..clicker::config::ExperimentConfig::default()
    };
    config.evaluative.vocabulary[0].key = "s".into();
    config.evaluative.vocabulary[1].label = "Bad\u{200b}".into();
    for (name, value) in [("num_minibatches", 1), ("hidden", 1024), ("num_envs", 64)] {
        config.ppo.insert(name.into(), value.into());
    }
    config.total_timesteps = Some(2_000_000);
    let created = app
        .post_json(
            "/api/v1/experiments",
            Some(ADMIN_TOKEN),
            &json!({"name": "today", "env": "cartpole", "config": config}),
        )
        .await;
    assert_eq!(
        created.status(),
        StatusCode::UNPROCESSABLE_ENTITY,
        "refused when new"
    );
    let id = app
        .store()
        .create_experiment(&clicker::store::NewExperiment {
            name: "stored earlier".into(),
            env_id: "cartpole".into(),
            config_json: serde_json::to_string(&config).unwrap(),
        })
        .await
        .unwrap();
    for change in [
        json!({"instructions": "Watch the pole."}),
        json!({"total_labels": 200}),
    ] {
        let response = app
            .patch_json(&format!("/api/v1/experiments/{}", id.0), &change)
            .await;
        let status = response.status();
        let body: Value = response.json().await.unwrap();
        assert_eq!(status, StatusCode::OK, "{change}: {body}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn creates_of_one_name_at_once_make_one_experiment_and_409s() {
    let app = std::sync::Arc::new(TestApp::spawn().await);
    let creates: Vec<_> = (0..8)
        .map(|_| {
            let app = app.clone();
            tokio::spawn(async move {
                let response = app
                    .post_json(
                        "/api/v1/experiments",
                        Some(ADMIN_TOKEN),
                        &json!({"name": "twin", "env": "cartpole", "config": {}}),
                    )
                    .await;
                let status = response.status();
                let body: Value = response.json().await.unwrap();
                (status, body)
            })
        })
        .collect();
    let mut created = 0;
    for create in creates {
        let (status, body) = create.await.unwrap();
        match status {
            StatusCode::CREATED => created += 1,
            StatusCode::CONFLICT => assert!(
                body["error"]["message"]
                    .as_str()
                    .unwrap()
                    .contains("already exists"),
                "{body}"
            ),
            other => panic!("{other}: {body}"),
        }
    }
    assert_eq!(created, 1);
}

#[tokio::test]
async fn a_segment_says_which_episode_and_step_it_starts_at() {
    let app = TestApp::spawn().await;
    let segment = app
        .store()
        .insert_segment(
            ExperimentId(1),
            &clicker::store::NewSegment {
                policy_version: 3,
                env_seed: 7,
                start_step: 40,
                length: 1,
                data_json: json!({"observations": [[0.0, 0.0, 0.0, 0.0]], "actions": [[1.0]]})
                    .to_string(),
                true_return: 1.0,
                clip_key: "0123456789abcdef0123456789abcdef".into(),
                clip_meta_json: "{}".into(),
            },
        )
        .await
        .unwrap();
    let body: Value = app
        .get_json(
            &format!("/api/v1/segments/{}", segment.0),
            Some(ADMIN_TOKEN),
        )
        .await;
    assert_eq!(
        (
            &body["policy_version"],
            &body["env_seed"],
            &body["start_step"]
        ),
        (&json!(3), &json!(7), &json!(40)),
        "{body}"
    );
}

#[tokio::test]
async fn a_path_that_is_not_utf8_a_query_id_that_is_no_id_and_a_401_answer_as_every_error_does() {
    let app = TestApp::spawn().await;
    for path in [
        "/api/v1/experiments/%FF",
        "/api/v1/tasks/%FF/truth",
        "/api/v1/experiments/%C3/labels",
    ] {
        let response = app.get(path, Some(ADMIN_TOKEN)).await;
        let status = response.status();
        assert!(status.is_client_error(), "{path}: {status}");
        assert_eq!(
            response.headers()["content-type"],
            "application/json",
            "{path}"
        );
        let body: Value = response.json().await.unwrap();
        assert!(body["error"]["code"].is_string(), "{path}: {body}");
        assert!(
            body["error"]["message"]
                .as_str()
                .is_some_and(|m| m.contains("UTF-8")),
            "{path}: {body}"
        );
    }
    // A query's id that is no id is a malformed request, as any bad query value is.
    for path in [
        "/api/v1/tasks/next?experiment=abc",
        "/api/v1/watch/next?experiment=0",
    ] {
        let trainer = app.new_trainer("q").await;
        let response = app.get(path, Some(&trainer)).await;
        assert_eq!(response.status(), StatusCode::BAD_REQUEST, "{path}");
        let body: Value = response.json().await.unwrap();
        assert!(
            body["error"]["message"]
                .as_str()
                .is_some_and(|m| m.contains("experiment must be a positive id")),
            "{path}: {body}"
        );
    }
    let unknown = app.get("/api/v1/me", Some("an-unknown-token")).await;
    assert_eq!(unknown.status(), StatusCode::UNAUTHORIZED);
    assert_eq!(
        unknown.headers()["www-authenticate"],
        "Bearer realm=\"clicker\""
    );
}

#[tokio::test]
async fn the_document_says_who_may_call_each_route_and_a_client_token_finds_it_so() {
    let app = TestApp::spawn().await;
    let doc = document(&app).await;
    let created: Value = app
        .post_json(
            "/api/v1/experiments/1/client-tokens",
            Some(ADMIN_TOKEN),
            &json!({"note": "robot"}),
        )
        .await
        .json()
        .await
        .unwrap();
    let client = created["token"]
        .as_str()
        .expect("a client token")
        .to_string();
    let mut client_ops = 0;
    for (method, template, tags) in operations(&doc) {
        let op = &doc["paths"][&template][method.as_str().to_lowercase()];
        let schemes: Vec<String> = op["security"]
            .as_array()
            .expect("every operation says who may call it")
            .iter()
            .flat_map(|r| r.as_object().unwrap().keys().cloned().collect::<Vec<_>>())
            .collect();
        // The layers' answers are documented on every operation.
        assert!(
            op["responses"]["429"].is_object(),
            "{method} {template}: no 429"
        );
        if !schemes.is_empty() && !tags.iter().any(|t| t == "public") {
            assert!(
                op["responses"]["401"].is_object(),
                "{method} {template}: no 401"
            );
        }
        if method != Method::GET {
            assert!(
                op["responses"]["503"].is_object(),
                "{method} {template}: no 503"
            );
        }
        let path = concrete(&template);
        let response = app
            .http
            .request(method.clone(), format!("{}{path}", app.url))
            .bearer_auth(&client)
            .json(&json!({}))
            .send()
            .await
            .unwrap();
        let status = response.status();
        let body: Value = response.json().await.unwrap_or(Value::Null);
        let refused_as_client = status == StatusCode::FORBIDDEN
            && body["error"]["message"]
                .as_str()
                .is_some_and(|m| m.contains("client token reaches only"));
        if schemes.contains(&"client".to_string()) {
            client_ops += 1;
            assert!(
                !refused_as_client,
                "{method} {path} lists the client token but refuses it: {body}"
            );
        } else if !schemes.is_empty() {
            assert!(
                refused_as_client,
                "{method} {path} does not list the client token but took it: {status} {body}"
            );
        }
    }
    assert!(client_ops >= 7, "only {client_ops} client operations");
}

/// The stored config says what runs, not what was left to defaults: with both kinds the
/// default rule (TAMER alone, which would ignore the preferences) runs as reward shaping,
/// and a press's credit has the environment's shape (gamma on CartPole).
#[tokio::test]
async fn an_experiments_config_names_the_rule_and_the_credit_shape_that_run() {
    let app = TestApp::spawn().await;
    let app = &app;
    let create = |name: &'static str, feedback: &'static str| async move {
        let body = json!({"name": name, "env": "cartpole", "config": {"feedback": feedback}});
        let created = app
            .post_json("/api/v1/experiments", Some(ADMIN_TOKEN), &body)
            .await;
        assert_eq!(created.status(), StatusCode::CREATED, "{name}");
        created
    };
    let both: Value = create("both", "both").await.json().await.unwrap();
    let evaluative = &both["config"]["evaluative"];
    assert_eq!(
        evaluative["combination"]["rule"], "reward_shaping",
        "{both}"
    );
    assert_eq!(evaluative["credit_shape"]["kind"], "gamma", "{both}");
    let history = app
        .get_json(
            &format!("/api/v1/experiments/{}/config-changes", both["id"]),
            Some(ADMIN_TOKEN),
        )
        .await;
    assert_eq!(
        history["changes"][0]["config"]["evaluative"]["combination"]["rule"], "reward_shaping",
        "{history}"
    );
    let presses: Value = create("presses", "evaluative").await.json().await.unwrap();
    assert_eq!(
        presses["config"]["evaluative"]["combination"]["rule"],
        "tamer"
    );
    assert_eq!(
        presses["config"]["evaluative"]["credit_shape"]["kind"],
        "gamma"
    );
    let pairs: Value = create("pairs", "pairs").await.json().await.unwrap();
    assert!(
        pairs["config"]["evaluative"]["credit_shape"].is_null(),
        "{pairs}"
    );
}

#[tokio::test]
async fn every_configuration_an_experiment_ran_under_is_kept_with_the_version_that_set_it() {
    let app = TestApp::spawn().await;
    let created: Value = app
        .post_json(
            "/api/v1/experiments",
            Some(ADMIN_TOKEN),
            &json!({"name": "audited", "env": "cartpole", "config": {"quota": 4}}),
        )
        .await
        .json()
        .await
        .unwrap();
    let id = created["id"].as_i64().unwrap();
    let path = format!("/api/v1/experiments/{id}");
    assert_eq!(
        app.patch_json(&path, &json!({"quota": 6})).await.status(),
        StatusCode::OK
    );
    // A refused change is no configuration the experiment ran under, and the same
    // settings again are no change.
    assert_eq!(
        app.patch_json(&path, &json!({"quota": 0})).await.status(),
        StatusCode::UNPROCESSABLE_ENTITY
    );
    for _ in 0..2 {
        assert_eq!(
            app.patch_json(&path, &json!({"quota": 6, "instructions": null}))
                .await
                .status(),
            StatusCode::OK
        );
    }
    let history = app
        .get_json(&format!("{path}/config-changes"), Some(ADMIN_TOKEN))
        .await;
    let changes = history["changes"].as_array().expect("changes");
    let quotas: Vec<&Value> = changes.iter().map(|c| &c["config"]["quota"]).collect();
    assert_eq!(quotas, [&json!(4), &json!(6)], "{history}");
    for change in changes {
        assert_eq!(change["software_version"], clicker::VERSION);
        assert!(change["created_at_ms"].as_i64().is_some());
    }
    // The latest is what the experiment says it runs with.
    let now = app.get_json(&path, Some(ADMIN_TOKEN)).await;
    assert_eq!(changes[1]["config"], now["config"]);
    let trainer = app.new_trainer("t").await;
    let refused = app
        .get(&format!("{path}/config-changes"), Some(&trainer))
        .await;
    assert_eq!(refused.status(), StatusCode::FORBIDDEN);
    assert_eq!(
        app.get("/api/v1/experiments/99/config-changes", Some(ADMIN_TOKEN))
            .await
            .status(),
        StatusCode::NOT_FOUND
    );
}
