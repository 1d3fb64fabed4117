//! Hardening over real HTTP: rate limits, security headers, hidden true returns, body limits and secrets kept out of logs.

mod common;

use clicker::config::FeedbackMode;
use common::{form_body, no_redirects, TestApp, ADMIN_TOKEN};
use reqwest::header::{RETRY_AFTER, SET_COOKIE};
use reqwest::StatusCode;
use serde_json::{json, Value};
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// Reads a 429's Retry-After (whole seconds) and error body; panics on anything else.
async fn rate_limited(response: reqwest::Response) -> (u64, String) {
    assert_eq!(response.status(), StatusCode::TOO_MANY_REQUESTS);
    let retry: u64 = response.headers()[RETRY_AFTER]
        .to_str()
        .expect("text")
        .parse()
        .expect("whole seconds");
    assert!(retry >= 1);
    let body: Value = response.json().await.expect("a JSON body");
    assert_eq!(body["error"]["code"], "rate_limited");
    (
        retry,
        body["error"]["message"].as_str().unwrap().to_string(),
    )
}

/// What one rate-limit bucket may let through: its burst, and `per_s` more for every second
/// since it was first asked. The tests refill at 1 request/s, so a machine slow enough to take
/// a second over a sequence sees a request more pass; they assert this bound, which a bucket
/// holds however slow the machine, not an exact count.
struct Budget {
    burst: u32,
    per_s: f64,
    since: Instant,
    granted: u32,
}

impl Budget {
    /// Starts counting; make it before the bucket's first request.
    fn new(burst: u32, per_s: u32) -> Budget {
        Budget {
            burst,
            per_s: f64::from(per_s),
            since: Instant::now(),
            granted: 0,
        }
    }

    /// How many answers the bucket may have given by now.
    fn allowed(&self) -> u32 {
        self.burst + (self.since.elapsed().as_secs_f64() * self.per_s).ceil() as u32
    }

    /// Counts an answer the bucket let through (anything but a 429); panics past the bound.
    fn passed(&mut self, what: &str) {
        self.granted += 1;
        assert!(
            self.granted <= self.allowed(),
            "{what}: {} answers let through in {:?}, more than a burst of {} and {} per second",
            self.granted,
            self.since.elapsed(),
            self.burst,
            self.per_s
        );
    }

    /// Sends `request` until it is refused with 429, counting the answers before it against
    /// the budget; returns the refusal.
    async fn refused<F: std::future::Future<Output = reqwest::Response>>(
        &mut self,
        what: &str,
        mut request: impl FnMut() -> F,
    ) -> reqwest::Response {
        for _ in 0..50 {
            let response = request().await;
            if response.status() == StatusCode::TOO_MANY_REQUESTS {
                return response;
            }
            self.passed(what);
        }
        panic!("{what}: 50 requests and no 429");
    }
}

#[tokio::test]
async fn a_trainer_past_their_burst_gets_429_with_retry_after_and_others_do_not() {
    let app = TestApp::spawn_with(|c| {
        c.trainer_requests_per_s = 1;
        c.trainer_burst = 5;
    })
    .await;
    let (busy, calm) = (app.new_trainer("busy").await, app.new_trainer("calm").await);
    let mut budget = Budget::new(5, 1);
    for _ in 0..5 {
        let ok = app.get("/api/v1/me", Some(&busy)).await;
        assert_eq!(ok.status(), StatusCode::OK);
        budget.passed("reads");
    }
    let refused = budget
        .refused("reads", || app.get("/api/v1/me", Some(&busy)))
        .await;
    let (_, message) = rate_limited(refused).await;
    assert!(
        message.contains("1 requests/s") && message.contains("per trainer"),
        "{message}"
    );
    // Writes are limited the same way, out of the same budget.
    let choice = json!({"choice": "left"});
    let label = budget
        .refused("writes after the reads", || {
            app.post_json("/api/v1/tasks/1/label", Some(&busy), &choice)
        })
        .await;
    rate_limited(label).await;
    let other = app.get("/api/v1/me", Some(&calm)).await;
    assert_eq!(other.status(), StatusCode::OK, "budgets are per trainer");
    let anonymous = app.get("/api/v1/experiments", None).await;
    assert_eq!(anonymous.status(), StatusCode::OK, "and not per IP");
}

#[tokio::test]
async fn an_ip_past_its_burst_without_a_credential_gets_429_but_its_trainers_do_not() {
    let app = TestApp::spawn_with(|c| {
        c.ip_requests_per_s = 1;
        c.ip_burst = 5;
    })
    .await;
    let trainer = app.new_trainer("behind the same NAT").await;
    let mut budget = Budget::new(5, 1);
    for _ in 0..5 {
        let ok = app.get("/api/v1/experiments", None).await;
        assert_eq!(ok.status(), StatusCode::OK);
        budget.passed("anonymous requests");
    }
    let refused = budget
        .refused("anonymous requests", || {
            app.get("/api/v1/experiments", None)
        })
        .await;
    let (_, message) = rate_limited(refused).await;
    assert!(message.contains("per client IP"), "{message}");
    // New sessions and sign-in attempts come out of the same budget.
    let session = budget
        .refused("new sessions", || app.get_page("/label", None))
        .await;
    rate_limited(session).await;
    let sign_in = budget
        .refused("sign-in attempts", || {
            app.post_form("/admin/login", None, &[("token", "guess")])
        })
        .await;
    rate_limited(sign_in).await;
    let ok = app.get("/api/v1/me", Some(&trainer)).await;
    assert_eq!(
        ok.status(),
        StatusCode::OK,
        "authenticated callers are apart"
    );
}

#[tokio::test]
async fn a_spoofed_forwarded_for_is_not_trusted_so_it_cannot_mint_a_fresh_ip_budget() {
    let app = TestApp::spawn_with(|c| {
        c.ip_requests_per_s = 1;
        c.ip_burst = 3;
    })
    .await;
    // Each request claims another client address, in every header a proxy might set; the
    // limiter keys on the socket's peer, so they all spend one budget.
    let (app, mut i) = (&app, 0u32);
    let mut budget = Budget::new(3, 1);
    let refused = budget
        .refused("anonymous requests from claimed addresses", || {
            i += 1;
            let claimed = format!("203.0.113.{i}");
            let request = app
                .http
                .get(format!("{}/api/v1/experiments", app.url))
                .header("x-forwarded-for", claimed.clone())
                .header("x-real-ip", claimed.clone())
                .header("forwarded", format!("for={claimed}"))
                .send();
            async { request.await.expect("request") }
        })
        .await;
    let (_, message) = rate_limited(refused).await;
    assert!(message.contains("per client IP"), "{message}");
    assert!(budget.granted >= 3, "the burst was let through first");
}

#[tokio::test]
async fn behind_a_trusted_proxy_each_client_has_its_own_ip_budget_and_health_checks_are_never_refused(
) {
    let app = TestApp::spawn_with(|c| {
        c.ip_requests_per_s = 1;
        c.ip_burst = 3;
        c.trusted_proxies = clicker::config::parse_trusted_proxies("127.0.0.1, ::1").unwrap();
    })
    .await;
    let trainer = app.new_trainer("behind the proxy").await;
    let from = |client: &'static str, token: Option<String>| {
        let mut request = app
            .http
            .get(format!("{}/api/v1/me", app.url))
            .header("x-forwarded-for", format!("6.6.6.6, {client}"));
        if let Some(token) = token {
            request = request.bearer_auth(token);
        }
        async { request.send().await.expect("request") }
    };
    // One client behind the proxy guesses tokens until its address is refused …
    let (mut budget, mut i) = (Budget::new(3, 1), 0);
    let refused = budget
        .refused("guesses from one client behind the proxy", || {
            i += 1;
            from("203.0.113.5", Some(format!("guess-{i}")))
        })
        .await;
    rate_limited(refused).await;
    // … and another client behind the same proxy is not: its participant labels on. (The
    // left-most address is what the client wrote itself, and is not believed.)
    let other = from("198.51.100.7", Some(trainer.clone())).await;
    assert_eq!(
        other.status(),
        StatusCode::OK,
        "another client behind the proxy"
    );
    let valid_from_guesser = from("203.0.113.5", Some(trainer)).await;
    assert_eq!(
        valid_from_guesser.status(),
        StatusCode::TOO_MANY_REQUESTS,
        "the guessing address waits, valid tokens too"
    );
    // A health check through the proxy is answered whatever the budgets.
    for _ in 0..10 {
        let health = app
            .http
            .get(format!("{}/healthz", app.url))
            .header("x-forwarded-for", "203.0.113.5")
            .send()
            .await
            .expect("request");
        assert_eq!(health.status(), StatusCode::OK);
    }
}

#[tokio::test]
async fn behind_a_proxy_that_rewrites_host_the_public_url_lets_our_pages_write_and_makes_the_links()
{
    let app = TestApp::spawn_with(|c| {
        c.public_url =
            Some(clicker::config::parse_public_url("https://study.example.org").unwrap());
    })
    .await;
    // The proxy reaches the server as 127.0.0.1:port (nginx's default Host); the browser
    // is on https://study.example.org.
    let page = app.get_page("/label", None).await;
    let set_cookie = page.headers()["set-cookie"].to_str().unwrap().to_string();
    assert!(set_cookie.contains("; Secure"), "{set_cookie}");
    let session = set_cookie.split(';').next().unwrap().to_string();
    let task = app.seed_pair(1.0, 2.0).await;
    let answer = |origin: &'static str| {
        app.http
            .post(format!("{}/api/v1/tasks/{}/label", app.url, task.0))
            .header("cookie", session.clone())
            .header("origin", origin)
            .json(&json!({"choice": "left"}))
            .send()
    };
    let other_site = answer("https://evil.example").await.unwrap();
    assert_eq!(other_site.status(), StatusCode::FORBIDDEN);
    let body: Value = other_site.json().await.unwrap();
    assert_eq!(body["error"]["code"], "cross_origin", "{body}");
    let ours = answer("https://study.example.org").await.unwrap();
    assert_eq!(ours.status(), StatusCode::CREATED);
    // The admin signs in from the dashboard's own page.
    let sign_in = no_redirects()
        .post(format!("{}/admin/login", app.url))
        .header("content-type", "application/x-www-form-urlencoded")
        .header("origin", "https://study.example.org")
        .body(form_body(&[("token", ADMIN_TOKEN)]))
        .send()
        .await
        .unwrap();
    assert_eq!(sign_in.status(), StatusCode::SEE_OTHER);
    assert!(sign_in.headers()["set-cookie"]
        .to_str()
        .unwrap()
        .contains("; Secure"));
    // Join links are on the public URL, whatever Host the proxy sent.
    let invite = app
        .post_json(
            "/api/v1/experiments/1/invites",
            Some(ADMIN_TOKEN),
            &json!({}),
        )
        .await;
    assert_eq!(invite.status(), StatusCode::CREATED);
    let invite: Value = invite.json().await.unwrap();
    let url = invite["url"].as_str().unwrap();
    assert!(url.starts_with("https://study.example.org/join/"), "{url}");
    let admin = app.admin_session().await;
    let created = app
        .post_form(
            "/admin/experiments/1/invites",
            Some(&admin.cookie),
            &[("csrf", &admin.csrf)],
        )
        .await;
    let html = created.text().await.unwrap();
    assert!(
        html.contains("https://study.example.org/join/") && !html.contains("127.0.0.1"),
        "the dashboard's links"
    );
}

#[tokio::test]
async fn guessed_tokens_spend_the_ip_budget_through_their_401s() {
    let app = TestApp::spawn_with(|c| {
        c.ip_requests_per_s = 1;
        c.ip_burst = 5;
    })
    .await;
    let mut budget = Budget::new(5, 1);
    for i in 0..5 {
        let guess = app.get("/api/v1/me", Some(&format!("guess-{i}"))).await;
        assert_eq!(guess.status(), StatusCode::UNAUTHORIZED);
        budget.passed("guesses");
    }
    let (app, mut i) = (&app, 5);
    let refused = budget
        .refused("guesses", || {
            i += 1;
            let guess = format!("guess-{i}");
            async move { app.get("/api/v1/me", Some(&guess)).await }
        })
        .await;
    let (_, message) = rate_limited(refused).await;
    // It says what spent the budget: the address's refused credentials, not "no token".
    assert!(
        message.contains("spent on tokens or sessions that were refused"),
        "{message}"
    );
    // Stale cookies mint new sessions, and cost the IP the same way.
    let stale = budget
        .refused("stale cookies after the guesses", || {
            app.get_page("/label", Some("clicker_session=not-a-session"))
        })
        .await;
    rate_limited(stale).await;
}

#[tokio::test]
async fn the_admin_is_never_limited() {
    let app = TestApp::spawn_with(|c| {
        c.trainer_requests_per_s = 1;
        c.trainer_burst = 2;
        c.ip_requests_per_s = 1;
        c.ip_burst = 2;
    })
    .await;
    for i in 0..40 {
        let response = app.get("/api/v1/experiments/1", Some(ADMIN_TOKEN)).await;
        assert_eq!(response.status(), StatusCode::OK, "request {i}");
    }
    let session = app.admin_session().await;
    for i in 0..20 {
        let page = app.get_page("/admin", Some(&session.cookie)).await;
        assert_eq!(page.status(), StatusCode::OK, "dashboard request {i}");
    }
}

#[tokio::test]
async fn a_client_token_spends_a_budget_of_its_own_and_gets_429_past_it() {
    let app = TestApp::spawn_with(|c| {
        c.trainer_requests_per_s = 1;
        c.trainer_burst = 2;
        c.client_requests_per_s = 1;
        c.client_burst = 6;
    })
    .await;
    let id = app.external_experiment("robot", json!({})).await;
    let client = app.client_token(id, "lab program").await;
    // More than a trainer's burst of 2, up to its own of 6; then 429 naming its limit.
    let mut budget = Budget::new(6, 1);
    let path = format!("/api/v1/experiments/{id}");
    for i in 0..6 {
        let ok = app.get(&path, Some(&client)).await;
        assert_eq!(ok.status(), StatusCode::OK, "request {i}");
        budget.passed("the client's requests");
    }
    let refused = budget
        .refused("the client's requests", || app.get(&path, Some(&client)))
        .await;
    let (_, message) = rate_limited(refused).await;
    assert!(message.contains("per client token"), "{message}");
    // The admin is still not limited.
    let admin = app
        .get(&format!("/api/v1/experiments/{id}"), Some(ADMIN_TOKEN))
        .await;
    assert_eq!(admin.status(), StatusCode::OK);
}

#[tokio::test]
async fn zero_turns_the_limits_off() {
    let app = TestApp::spawn_with(|c| {
        c.ip_requests_per_s = 0;
        c.ip_burst = 1;
    })
    .await;
    for _ in 0..100 {
        assert_eq!(
            app.get("/api/v1/experiments", None).await.status(),
            StatusCode::OK
        );
    }
}

fn assert_security_headers(response: &reqwest::Response, what: &str) {
    let headers = response.headers();
    let csp = headers
        .get("content-security-policy")
        .unwrap_or_else(|| panic!("{what}: no CSP"))
        .to_str()
        .unwrap();
    assert!(csp.contains("frame-ancestors 'none'"), "{what}: {csp}");
    assert!(csp.contains("default-src 'self'"), "{what}: {csp}");
    assert_eq!(
        headers.get("x-content-type-options").map(|v| v.as_bytes()),
        Some(&b"nosniff"[..]),
        "{what}"
    );
    assert!(headers.get("referrer-policy").is_some(), "{what}");
}

#[tokio::test]
async fn pages_api_answers_clips_static_files_and_errors_carry_the_security_headers() {
    let app = TestApp::spawn_with(|c| {
        c.trainer_requests_per_s = 1;
        c.trainer_burst = 4;
    })
    .await;
    app.seed_pair(1.0, 2.0).await;
    let trainer = app.new_trainer("t").await;
    let next = app.get("/api/v1/tasks/next", Some(&trainer)).await;
    assert_eq!(next.status(), StatusCode::OK);
    assert_security_headers(&next, "API JSON");
    let task: Value = next.json().await.unwrap();
    let clip_url = task["clips"][0]["url"].as_str().expect("clip url");
    let clip = app.get(clip_url, None).await;
    assert_eq!(clip.status(), StatusCode::OK);
    assert_security_headers(&clip, "clip");
    for (path, what) in [
        ("/label", "page"),
        ("/admin/login", "dashboard page"),
        ("/static/player.js", "static file"),
        ("/api/v1/no-such-route", "404 error"),
        ("/api/v1/tasks/next", "401 error"),
    ] {
        assert_security_headers(&app.get_page(path, None).await, what);
    }
    // Past the trainer's burst of 4 (the task already took one): a 429 comes within a
    // handful of requests, or the limiter is not there.
    let mut last = app.get("/api/v1/me", Some(&trainer)).await;
    for _ in 0..50 {
        if last.status() == StatusCode::TOO_MANY_REQUESTS {
            break;
        }
        last = app.get("/api/v1/me", Some(&trainer)).await;
    }
    assert_eq!(
        last.status(),
        StatusCode::TOO_MANY_REQUESTS,
        "50 requests past a burst of 4 and no 429"
    );
    assert_security_headers(&last, "429 error");
}

/// What no trainer may ever see: the names of the hidden fields, and the values seeded in
/// them — the pair's one-step segments' true returns (each its step's reward too), the watch
/// clip's true reward of 31.0625 a step and 621.25 a segment.
const HIDDEN_KEYS: [&str; 2] = ["true_return", "true_rewards"];
const HIDDEN_VALUES: [&str; 4] = ["4242.125", "1717.5", "31.0625", "621.25"];

fn assert_hides_true_returns(body: &str, what: &str) {
    for needle in HIDDEN_KEYS.iter().chain(&HIDDEN_VALUES) {
        assert!(!body.contains(needle), "{what} shows {needle:?}: {body}");
    }
}

/// How a trainer's requests say who they are: a bearer token, or a browser session's cookie.
#[derive(Clone, Copy)]
enum Caller<'a> {
    Token(&'a str),
    Cookie(&'a str),
}

impl Caller<'_> {
    fn on(self, request: reqwest::RequestBuilder) -> reqwest::RequestBuilder {
        match self {
            Caller::Token(token) => request.bearer_auth(token),
            Caller::Cookie(cookie) => request.header(reqwest::header::COOKIE, cookie),
        }
    }

    fn name(self) -> &'static str {
        match self {
            Caller::Token(_) => "with a token",
            Caller::Cookie(_) => "with a session cookie",
        }
    }

    /// The status and body of a GET of `path` (redirects not followed).
    async fn get(self, app: &TestApp, path: &str) -> (StatusCode, String) {
        let response = self
            .on(common::no_redirects().get(format!("{}{path}", app.url)))
            .send()
            .await
            .expect("request");
        let status = response.status();
        (status, response.text().await.expect("a body"))
    }

    /// The status and body of a POST of `body` as JSON to `path`.
    async fn post(self, app: &TestApp, path: &str, body: &Value) -> (StatusCode, String) {
        let response = self
            .on(app.http.post(format!("{}{path}", app.url)).json(body))
            .send()
            .await
            .expect("request");
        let status = response.status();
        (status, response.text().await.expect("a body"))
    }
}

/// GETs every one of `paths` as `caller`, checks that no answer holds a hidden value, and
/// returns how many answered 200.
async fn gets_hide_true_returns(app: &TestApp, caller: Caller<'_>, paths: &[String]) -> usize {
    let mut reached = 0;
    for path in paths {
        let (status, body) = caller.get(app, path).await;
        let what = format!("{path} {}", caller.name());
        assert!(status.as_u16() < 500, "{what}: {status} {body}");
        if status == StatusCode::OK {
            reached += 1;
        }
        if path.ends_with("openapi.json") {
            // The document names the admin's fields; it must not hold any value.
            for value in HIDDEN_VALUES {
                assert!(!body.contains(value), "{what} shows {value:?}");
            }
        } else {
            assert_hides_true_returns(&body, &what);
        }
    }
    reached
}

/// Takes a pair and labels it, and presses on the watch clip of `watching`, as `caller`:
/// neither the answers handing them out nor the receipts hold a hidden value.
async fn receipts_hide_true_returns(app: &TestApp, caller: Caller<'_>, watching: i64) {
    let who = caller.name();
    let (status, body) = caller.get(app, "/api/v1/tasks/next?experiment=1").await;
    assert_eq!(status, StatusCode::OK, "a pair {who}: {body}");
    assert_hides_true_returns(&body, &format!("the pair handed out {who}"));
    let task: Value = serde_json::from_str(&body).expect("a task");
    let label = format!("/api/v1/tasks/{}/label", task["id"]);
    let choice = json!({"choice": "left", "response_ms": 900});
    let (status, receipt) = caller.post(app, &label, &choice).await;
    assert_eq!(status, StatusCode::CREATED, "a label {who}: {receipt}");
    assert_hides_true_returns(&receipt, &format!("the label's receipt {who}"));

    let next = format!("/api/v1/watch/next?experiment={watching}");
    let (status, body) = caller.get(app, &next).await;
    assert_eq!(status, StatusCode::OK, "a watch clip {who}: {body}");
    let clip: Value = serde_json::from_str(&body).expect("a watch clip");
    let presses = format!("/api/v1/watch/{}/presses", clip["clip_id"]);
    let batch = json!({
        "presses": [{"id": "p-1", "frame": 3, "word": "good",
                     "at_ms": 1_700_000_000_000i64, "display_fps": 25.0}],
        "frames_watched": 5,
    });
    let (status, receipt) = caller.post(app, &presses, &batch).await;
    assert_eq!(status, StatusCode::OK, "presses {who}: {receipt}");
    assert!(receipt.contains("\"accepted\":1"), "{receipt}");
    assert_hides_true_returns(&receipt, &format!("the presses' receipt {who}"));
}

#[tokio::test]
async fn no_answer_a_trainer_can_reach_contains_true_returns() {
    let app = TestApp::spawn().await;
    // A pair for the trainer with a token, and one for the browser session.
    for _ in 0..2 {
        app.seed_pair(4242.125, 1717.5).await;
    }
    let watching = app
        .experiment_with("watching", FeedbackMode::Evaluative)
        .await;
    app.seed_watch_clip_rewarding(watching, 1, 25.0, 31.0625)
        .await;
    let trainer = app.new_trainer("curious").await;

    // Every GET of the API document that a trainer may call, ids filled with the seeded ones.
    let doc: Value = app.get_json("/api/v1/openapi.json", None).await;
    let mut paths = vec![
        "/api/v1/tasks/next".to_string(),
        format!("/api/v1/watch/next?experiment={watching}"),
        format!("/api/v1/experiments/{watching}"),
    ];
    for (path, item) in doc["paths"].as_object().unwrap() {
        let Some(op) = item.get("get") else { continue };
        let tags = op["tags"].as_array().cloned().unwrap_or_default();
        if tags.iter().any(|t| t == "admin") {
            continue;
        }
        paths.push(path.replace("{id}", "1").replace("{clip_id}", "1"));
    }
    let by_token = Caller::Token(&trainer);
    let reached = gets_hide_true_returns(&app, by_token, &paths).await;
    assert!(
        reached >= 6,
        "only {reached} of {} GETs answered",
        paths.len()
    );
    receipts_hide_true_returns(&app, by_token, watching.0).await;

    // The pages, through a browser session, and the same GETs and writes with its cookie.
    let first = app.get_page("/label", None).await;
    let cookie = first.headers()[SET_COOKIE]
        .to_str()
        .unwrap()
        .split(';')
        .next()
        .unwrap()
        .to_string();
    for page in [
        "/",
        "/label",
        "/label?experiment=1",
        &format!("/watch?experiment={watching}"),
        "/done",
    ] {
        let body = app.page_text(page, Some(&cookie)).await;
        assert_hides_true_returns(&body, page);
    }
    let by_cookie = Caller::Cookie(&cookie);
    let reached = gets_hide_true_returns(&app, by_cookie, &paths).await;
    assert!(
        reached >= 6,
        "only {reached} of {} GETs answered the session",
        paths.len()
    );
    receipts_hide_true_returns(&app, by_cookie, watching.0).await;
}

#[tokio::test]
async fn oversized_bodies_get_a_413_json_error_on_admin_routes_and_forms() {
    let app = TestApp::spawn().await;
    // A route that takes an experiment's settings takes instructions of 20,000 characters
    // in any script (emoji: 80 KB of JSON, more than the 64 KiB of other routes)...
    let emoji = "\u{1f600}".repeat(20_000);
    let create = app
        .post_json(
            "/api/v1/experiments",
            Some(ADMIN_TOKEN),
            &json!({"name": "emoji", "env": "external",
                    "config": {"instructions": emoji, "total_labels": null}}),
        )
        .await;
    assert_eq!(create.status(), StatusCode::CREATED);
    // ... and no more.
    let huge = "x".repeat(400_000);
    let create = app
        .post_json(
            "/api/v1/experiments",
            Some(ADMIN_TOKEN),
            &json!({"name": huge, "env": "cartpole"}),
        )
        .await;
    assert_eq!(create.status(), StatusCode::PAYLOAD_TOO_LARGE);
    let body: Value = create.json().await.expect("a JSON body");
    assert_eq!(body["error"]["code"], "payload_too_large");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("305536 bytes"),
        "{body}"
    );
    let huge = "x".repeat(200_000);
    let form = app
        .post_form("/admin/login", None, &[("token", huge.as_str())])
        .await;
    assert_eq!(form.status(), StatusCode::PAYLOAD_TOO_LARGE);
}

/// Reads what the server sends on `stream` until it closes the connection, or `within` passes
/// (then `None`: the server still holds it).
async fn read_until_closed(
    stream: &mut tokio::net::TcpStream,
    within: std::time::Duration,
) -> Option<String> {
    use tokio::io::AsyncReadExt;
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    let read_all = async {
        loop {
            match stream.read(&mut buf).await {
                Ok(0) | Err(_) => break,
                Ok(n) => got.extend_from_slice(&buf[..n]),
            }
        }
    };
    tokio::time::timeout(within, read_all).await.ok()?;
    Some(String::from_utf8_lossy(&got).into_owned())
}

#[tokio::test]
async fn a_client_that_stalls_in_its_headers_or_body_is_cut_off_and_connections_are_capped() {
    use tokio::io::AsyncWriteExt;
    let app = TestApp::spawn_with(|c| {
        c.read_timeout_secs = 1;
        c.max_connections = 3;
    })
    .await;
    let connect = || tokio::net::TcpStream::connect(app.app.addr);
    let long = std::time::Duration::from_secs(10);

    // Headers sent a piece at a time and never finished: closed after the read timeout.
    let started = Instant::now();
    let mut headers = connect().await.expect("connects");
    headers
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        .await
        .expect("sent");
    let answer = read_until_closed(&mut headers, long).await;
    assert!(
        answer.is_some(),
        "a stalled request head holds its connection"
    );
    assert!(started.elapsed() >= std::time::Duration::from_millis(900));
    assert!(
        !answer.unwrap_or_default().contains("200 OK"),
        "an unfinished request was answered"
    );

    // A body that stops half-way: a 400 naming the body, not a connection held for ever.
    let trainer = app.new_trainer("stall").await;
    let mut body = connect().await.expect("connects");
    body.write_all(
        format!(
            "POST /api/v1/tasks/1/label HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {trainer}\r\n\
             Content-Type: application/json\r\nContent-Length: 100\r\n\r\n{{\"choice\":"
        )
        .as_bytes(),
    )
    .await
    .expect("sent");
    let answer = read_until_closed(&mut body, long)
        .await
        .expect("a stalled body holds its connection");
    assert!(answer.starts_with("HTTP/1.1 400"), "{answer}");
    assert!(
        answer.contains("\"error\"") && answer.contains("timeout"),
        "not the JSON error naming the timeout: {answer}"
    );

    // A body fed a byte just inside each read timeout: the whole request has ten read
    // timeouts (10 s here), then a 408.
    let started = Instant::now();
    let mut drip = connect().await.expect("connects");
    drip.write_all(
        format!(
            "POST /api/v1/tasks/1/label HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {trainer}\r\n\
             Content-Type: application/json\r\nContent-Length: 1000\r\n\r\n{{"
        )
        .as_bytes(),
    )
    .await
    .expect("sent");
    let dripping = async {
        loop {
            tokio::time::sleep(std::time::Duration::from_millis(400)).await;
            if drip.write_all(b" ").await.is_err() {
                break;
            }
        }
    };
    let _ = tokio::time::timeout(std::time::Duration::from_secs(11), dripping).await;
    let answer = read_until_closed(&mut drip, long)
        .await
        .expect("a drip-fed body holds its connection");
    assert!(answer.starts_with("HTTP/1.1 408"), "{answer}");
    assert!(
        answer.contains("\"request_timeout\"") && answer.contains("within 10 s"),
        "not the JSON error naming the timeout: {answer}"
    );
    assert!(started.elapsed() >= std::time::Duration::from_secs(9));

    // Three idle connections take every slot: a fourth client waits in the backlog until
    // the read timeout frees one, then is served.
    let mut idle = Vec::new();
    for _ in 0..3 {
        idle.push(connect().await.expect("connects"));
    }
    let waited = Instant::now();
    let health = app
        .http
        .get(format!("{}/healthz", app.url))
        .timeout(long)
        .send()
        .await
        .expect("served once a slot frees");
    assert_eq!(health.status(), StatusCode::OK);
    assert!(
        waited.elapsed() >= std::time::Duration::from_millis(500),
        "served at once though every slot was taken ({:?})",
        waited.elapsed()
    );
    drop(idle);
}

#[tokio::test]
async fn one_address_cannot_hold_every_connection_and_is_told_why_it_waits() {
    let app = TestApp::spawn_with(|c| c.max_connections_per_ip = 2).await;
    let connect = || tokio::net::TcpStream::connect(app.app.addr);
    let fresh = || reqwest::Client::builder().build().expect("client");
    let mut idle = vec![
        connect().await.expect("connects"),
        connect().await.expect("connects"),
    ];
    // Let the server count both before the third arrives.
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    let refused = fresh()
        .get(format!("{}/healthz", app.url))
        .send()
        .await
        .expect("answered");
    assert_eq!(refused.status(), StatusCode::SERVICE_UNAVAILABLE);
    assert_eq!(
        refused
            .headers()
            .get(RETRY_AFTER)
            .and_then(|v| v.to_str().ok()),
        Some("5")
    );
    let body: Value = refused.json().await.expect("json");
    assert_eq!(body["error"]["code"], "too_many_connections", "{body}");

    // One closed, a new connection is served.
    idle.pop();
    let mut served = None;
    for _ in 0..40 {
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        let status = fresh()
            .get(format!("{}/healthz", app.url))
            .send()
            .await
            .expect("answered")
            .status();
        if status == StatusCode::OK {
            served = Some(status);
            break;
        }
    }
    assert_eq!(
        served,
        Some(StatusCode::OK),
        "the closed connection's place was not freed"
    );
    drop(idle);

    // A trusted proxy carries everyone's connections: it is not counted.
    let proxied = TestApp::spawn_with(|c| {
        c.max_connections_per_ip = 1;
        c.trusted_proxies = clicker::config::parse_trusted_proxies("127.0.0.1").expect("parses");
    })
    .await;
    let _held = tokio::net::TcpStream::connect(proxied.app.addr)
        .await
        .expect("connects");
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    let status = fresh()
        .get(format!("{}/healthz", proxied.url))
        .send()
        .await
        .expect("answered")
        .status();
    assert_eq!(status, StatusCode::OK);
}

#[tokio::test]
async fn refused_connections_of_one_address_do_not_keep_another_waiting() {
    let app = TestApp::spawn_with(|c| {
        c.max_connections = 6;
        c.max_connections_per_ip = 2;
        c.read_timeout_secs = 15;
    })
    .await;
    // 127.0.0.1 holds its two and opens six more, answered 503 and left open: each keeps
    // a slot only for the refusal's grace, not until the 15 s read timeout.
    let mut held = Vec::new();
    for _ in 0..8 {
        held.push(
            tokio::net::TcpStream::connect(app.app.addr)
                .await
                .expect("connects"),
        );
    }
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let other = reqwest::Client::builder()
        .local_address(std::net::IpAddr::from([127, 0, 0, 2]))
        .build()
        .expect("client");
    let started = Instant::now();
    let status = other
        .get(format!("{}/healthz", app.url))
        .timeout(std::time::Duration::from_secs(30))
        .send()
        .await
        .expect("served")
        .status();
    assert_eq!(status, StatusCode::OK);
    assert!(
        started.elapsed() < std::time::Duration::from_secs(7),
        "another address waited {:?} behind one address's refused connections",
        started.elapsed()
    );
    drop(held);
}

#[tokio::test]
async fn a_client_that_stops_reading_its_answers_is_cut_off_and_frees_its_connection() {
    use tokio::io::AsyncWriteExt;
    let app = TestApp::spawn_with(|c| {
        c.read_timeout_secs = 1;
        c.max_connections = 1;
        c.ip_requests_per_s = 0;
    })
    .await;
    // Far more answer than the socket buffers hold (each copy ~28 KB), asked for in one
    // go and never read.
    let socket = tokio::net::TcpSocket::new_v4().expect("socket");
    socket.set_recv_buffer_size(4096).expect("buffer size");
    let mut stuck = socket.connect(app.app.addr).await.expect("connects");
    let requests = "GET /static/watch.js HTTP/1.1\r\nHost: x\r\nAccept-Encoding: identity\r\n\r\n"
        .repeat(3000);
    let writer = tokio::spawn(async move {
        let _ = stuck.write_all(requests.as_bytes()).await;
        // Held open, unread, until the test ends.
        tokio::time::sleep(std::time::Duration::from_secs(60)).await;
        drop(stuck);
    });
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    // The only slot is the stuck client's: the next is served once its stall is cut off.
    let waited = Instant::now();
    let health = reqwest::Client::new()
        .get(format!("{}/healthz", app.url))
        .timeout(std::time::Duration::from_secs(20))
        .send()
        .await
        .expect("served once the stuck client is cut off");
    assert_eq!(health.status(), StatusCode::OK);
    assert!(
        waited.elapsed() >= std::time::Duration::from_millis(500),
        "served at once: the stuck client did not hold the slot ({:?})",
        waited.elapsed()
    );
    writer.abort();
}

/// A log writer into a shared buffer.
#[derive(Clone, Default)]
struct Captured(Arc<Mutex<Vec<u8>>>);

impl std::io::Write for Captured {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl<'w> tracing_subscriber::fmt::MakeWriter<'w> for Captured {
    type Writer = Captured;
    fn make_writer(&'w self) -> Captured {
        self.clone()
    }
}

// The process-wide subscriber, not a thread's: a thread's misses events while other tests
// run (tracing caches each call site's interest across threads), and what other tests log
// must not hold the secrets either.
#[tokio::test]
async fn neither_the_admin_token_nor_trainer_tokens_appear_in_the_logs() {
    let out = Captured::default();
    let subscriber = clicker::logging::subscriber(
        clicker::logging::LogFormat::Json,
        tracing_subscriber::EnvFilter::new("trace"),
        out.clone(),
    );
    tracing::subscriber::set_global_default(subscriber).expect("the only subscriber");
    let app = TestApp::spawn().await;
    app.seed_pair(1.0, 2.0).await;
    let trainer = app.new_trainer("t").await;
    let task: Value = app.get_json("/api/v1/tasks/next", Some(&trainer)).await;
    let path = format!("/api/v1/tasks/{}/label", task["id"]);
    app.post_json(&path, Some(&trainer), &json!({"choice": "left"}))
        .await;
    app.post_json(&path, Some(&trainer), &json!({"choice": "nope"}))
        .await;
    app.get("/api/v1/experiments/1", Some(ADMIN_TOKEN)).await;
    app.get("/api/v1/trainers", Some(ADMIN_TOKEN)).await;
    let session = app.admin_session().await;
    app.post_form("/admin/login", None, &[("token", "wrong-admin-token")])
        .await;
    let page = app.get_page("/label", None).await;
    let trainer_cookie = page.headers()[SET_COOKIE].to_str().unwrap().to_string();
    let trainer_session = trainer_cookie
        .split(';')
        .next()
        .unwrap()
        .trim_start_matches("clicker_session=")
        .to_string();
    let admin_session = session
        .cookie
        .trim_start_matches("clicker_admin=")
        .to_string();
    // A participant's study link: the invite's code in the path, their Prolific id in the query.
    let invite = app
        .app
        .state
        .create_invite(
            clicker::domain::ExperimentId(1),
            &clicker::http::CreateInvite::default(),
        )
        .await
        .expect("invite");
    let prolific_pid = "5f0c1d2e3a4b5c6d7e8f9a0b";
    let joined = app
        .get_page(
            &format!(
                "{}?PROLIFIC_PID={prolific_pid}&STUDY_ID=s1&SESSION_ID=x1",
                invite.join_path()
            ),
            None,
        )
        .await;
    assert_eq!(joined.status(), StatusCode::SEE_OTHER, "the invite admits");
    // A researcher's program with its client token.
    let id = app.external_experiment("robot", json!({})).await;
    let client = app.client_token(id, "lab program").await;
    let read = app
        .get(&format!("/api/v1/experiments/{id}"), Some(&client))
        .await;
    assert_eq!(read.status(), StatusCode::OK, "the client token reads");

    let logged = String::from_utf8(out.0.lock().unwrap().clone()).unwrap();
    assert!(
        logged.contains("\"request\""),
        "nothing was captured: {logged}"
    );
    for (secret, what) in [
        (ADMIN_TOKEN, "the admin token"),
        (trainer.as_str(), "a trainer token"),
        (trainer_session.as_str(), "a trainer session"),
        (admin_session.as_str(), "an admin session"),
        ("wrong-admin-token", "a sign-in attempt"),
        (invite.code.as_str(), "an invite code"),
        (prolific_pid, "a participant's Prolific id"),
        (client.as_str(), "a client token"),
    ] {
        assert!(secret.len() >= 16, "{what}: {secret}");
        assert!(!logged.contains(secret), "{what} was logged");
    }
}

#[tokio::test]
async fn padding_the_authorization_header_is_the_same_credential_to_the_rate_limit() {
    let app = TestApp::spawn_with(|c| {
        c.trainer_requests_per_s = 1;
        c.trainer_burst = 3;
    })
    .await;
    let trainer = app.new_trainer("padder").await;
    let mut budget = Budget::new(3, 1);
    let padded = |pad: usize| {
        app.http
            .get(format!("{}/api/v1/me", app.url))
            .header(
                "authorization",
                format!("Bearer {}{trainer}{}", " ".repeat(pad), " ".repeat(pad % 3)),
            )
            .send()
    };
    for pad in 0..3 {
        let response = padded(pad).await.unwrap();
        assert_eq!(response.status(), StatusCode::OK, "pad {pad}");
        budget.passed("padded tokens");
    }
    // Each further padding is yet another spelling of the same token, and is refused.
    let mut pad = 3;
    let refused = budget
        .refused("padded tokens", || {
            pad += 1;
            let request = padded(pad);
            async { request.await.unwrap() }
        })
        .await;
    rate_limited(refused).await;
    // A bearer with no token is a clear 401, not a credential (HTTP drops the trailing
    // space, so the header reads "Bearer").
    let empty = app
        .http
        .get(format!("{}/api/v1/me", app.url))
        .header("authorization", "Bearer ")
        .send()
        .await
        .unwrap();
    assert_eq!(empty.status(), StatusCode::UNAUTHORIZED);
    let body: Value = empty.json().await.unwrap();
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("Bearer <token>"),
        "{body}"
    );
}

#[tokio::test]
async fn random_cookies_on_public_routes_spend_the_ip_budget() {
    let app = TestApp::spawn_with(|c| {
        c.ip_requests_per_s = 1;
        c.ip_burst = 5;
    })
    .await;
    let mut budget = Budget::new(5, 1);
    for i in 0..5 {
        let ok = app
            .get_page(
                "/api/v1/experiments",
                Some(&format!("clicker_session=made-up-{i}")),
            )
            .await;
        assert_eq!(ok.status(), StatusCode::OK, "request {i}");
        budget.passed("made-up cookies");
    }
    let (app, mut i) = (&app, 5);
    let refused = budget
        .refused("made-up cookies", || {
            i += 1;
            let cookie = format!("clicker_session=made-up-{i}");
            async move { app.get_page("/api/v1/experiments", Some(&cookie)).await }
        })
        .await;
    let (_, message) = rate_limited(refused).await;
    assert!(message.contains("per client IP"), "{message}");
}

#[tokio::test]
async fn a_new_admin_token_ends_the_dashboard_sessions_signed_in_with_the_old_one() {
    let app = TestApp::spawn().await;
    let session = app.admin_session().await;
    let page = app.get_page("/admin", Some(&session.cookie)).await;
    assert_eq!(page.status(), StatusCode::OK);
    app.store()
        .set_admin_token_hash(&clicker::http::hash_token("a-new-admin-token-0123456789"))
        .await
        .unwrap();
    let page = app.get_page("/admin", Some(&session.cookie)).await;
    assert_eq!(page.status(), StatusCode::SEE_OTHER, "back to the sign-in");
    assert_eq!(page.headers()["location"], "/admin/login");
    let old = app.get("/api/v1/trainers", Some(ADMIN_TOKEN)).await;
    assert_eq!(old.status(), StatusCode::UNAUTHORIZED);
    let new = app
        .get("/api/v1/trainers", Some("a-new-admin-token-0123456789"))
        .await;
    assert_eq!(new.status(), StatusCode::OK);
}

/// Starts a server (without workers, on a fresh data directory) with the admin token
/// `token` and the test's `adjust`ments; the error it refuses with, if it does.
async fn start_with(
    token: &str,
    adjust: impl FnOnce(&mut clicker::config::Config),
) -> Result<(), String> {
    let dir = tempfile::tempdir().unwrap();
    let mut config = clicker::config::Config {
        bind: "127.0.0.1:0".parse().unwrap(),
        data_dir: dir.path().to_path_buf(),
        admin_token: Some(clicker::config::Secret::new(token)),
        start_workers: false,
        ..clicker::config::Config::default()
    };
    adjust(&mut config);
    let app = clicker::App::start(config)
        .await
        .map_err(|e| format!("{e:#}"))?;
    app.shutdown().await.expect("it shuts down");
    Ok(())
}

#[tokio::test]
async fn the_server_refuses_to_start_with_an_empty_short_or_non_ascii_admin_token() {
    for (token, expected) in [
        ("", "at least 16 characters"),
        ("secret", "at least 16 characters (it is 6)"),
        ("a long token with spaces", "spaces"),
        // An `Authorization` header carries visible ASCII only: the API could never be
        // reached with it, though the dashboard's form would take it.
        ("Grüße-aus-München-2026", "visible ASCII"),
    ] {
        let error = match start_with(token, |_| {}).await {
            Ok(()) => panic!("started with the admin token {token:?}"),
            Err(e) => e,
        };
        assert!(error.contains(expected), "{token:?}: {error}");
    }
}

#[tokio::test]
async fn the_server_starts_with_a_lease_or_body_limit_at_its_bounds_and_refuses_one_past_naming_it()
{
    type Set = fn(&mut clicker::config::Config, u64);
    let settings: [(&str, Set, u64, u64); 3] = [
        ("lease_ttl_secs", |c, v| c.lease_ttl_secs = v, 1, 86_400),
        (
            "max_body_bytes",
            |c, v| c.max_body_bytes = v as usize,
            4 * 1024,
            64 * 1024 * 1024,
        ),
        (
            "max_upload_bytes",
            |c, v| c.max_upload_bytes = v as usize,
            64 * 1024,
            1024 * 1024 * 1024,
        ),
    ];
    for (name, set, low, high) in settings {
        for value in [low, high] {
            let started = start_with(ADMIN_TOKEN, |c| set(c, value)).await;
            assert_eq!(started, Ok(()), "{name} = {value} is within its bounds");
        }
        for value in [low - 1, high + 1] {
            let error = match start_with(ADMIN_TOKEN, |c| set(c, value)).await {
                Ok(()) => panic!("started with {name} = {value}"),
                Err(e) => e,
            };
            let says = format!("{name} must be between {low} and {high} (it is {value})");
            assert!(error.contains(&says), "{name} = {value}: {error}");
        }
    }
}
